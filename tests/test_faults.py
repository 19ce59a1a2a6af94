"""Faults: unstable physics contained, checkpoints that survive SIGKILL, and a real
``python -m quadstep.train`` killed at random moments, resumed, and compared bit for
bit with an uninterrupted run of the same seed.

Kill moments come from a seeded RNG (reproducible plans); where each one landed
(startup, mid-loop, final evaluation) is printed with ``pytest -s`` and checked.
"""

import copy
import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_SETS

from quadstep._mjx import mjx
from quadstep.model import ann, rollout
from quadstep.runs import checkpoint, rundir

ROOT = Path(__file__).resolve().parent.parent

# ----------------------------------------------------------------------------- unstable physics


def _unstable_model(world, gain: float = 1.0, timestep: float | None = None):
    """A copy of the world's model with servo gains (and force limits) scaled, or a timestep set."""
    m = copy.deepcopy(world.model)
    m.actuator_gainprm[:, 0] *= gain
    m.actuator_biasprm[:, 1] *= gain
    m.actuator_forcerange[:] *= gain
    if timestep is not None:
        m.opt.timestep = timestep
    return m


INJECTIONS = [
    pytest.param({"timestep": 0.2}, id="timestep 0.2 s"),
    pytest.param({"timestep": 1.0}, id="timestep 1 s"),
    # MJX compiles the servo gains in as constants: this one costs a second compilation
    pytest.param({"gain": 1e3}, id="servo gains x1000", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("injection", INJECTIONS)
def test_an_unstable_episode_stops_at_the_blow_up_and_scores_the_worst(
    tiny_world, tiny_cfg, tiny_mjx, injection
):
    """Per episode (analysis path, same compiled rollout): finite records, frozen from the
    step the physics blew up, fitness 0 (every stable episode scores > 0)."""
    genome = ann.prior_mean(tiny_cfg.ann)
    starts = rollout.run_starts(tiny_mjx.world, tiny_mjx.cfg, 0, "heldout")
    calm = tiny_mjx.evaluate(genome, starts)
    assert not calm.summary.unstable.any() and (calm.summary.fitness > 0).all()

    wild = copy.copy(tiny_mjx)  # same compiled function, another model
    wild.mx = mjx.put_model(_unstable_model(tiny_world, **injection))
    s, t = wild.evaluate(genome, starts)
    assert s.unstable.all() and not s.fallen.any() and not s.reached.any()
    np.testing.assert_array_equal(s.fitness, 0.0)
    for name, x in t._asdict().items():
        assert np.isfinite(np.asarray(x, float)).all(), name
    for i in range(len(s.fitness)):
        active = t.active[i]
        stop = int(np.argmin(active)) if not active.all() else len(active)
        assert stop < len(active) and not active[stop:].any(), "the episode must stop and stay stopped"
        # the blown-up step is discarded: the state is frozen from there on
        frozen = t.pos[i, stop + 1 :]
        assert (frozen == frozen[:1]).all()
        assert np.isfinite(s.final_distance[i])


@pytest.mark.parametrize("injection", INJECTIONS)
def test_unstable_physics_never_reaches_the_strategy_or_the_best_genome(tiny_evolver, tiny_world, injection):
    """Evolution on a model that blows up for every genome: every episode counted unstable,
    scored 0, and the strategy state, best genome and metrics stay finite."""
    ev, _, rep = tiny_evolver
    cfg = ev.cfg
    bad = jax.device_put(mjx.put_model(_unstable_model(tiny_world, **injection)), rep)
    init = ev.init()
    state, m = ev.block(bad, jax.device_put(init, rep), jnp.int32(cfg.ga.generations))
    state, m = jax.device_get(state), jax.device_get(m)
    episodes = cfg.ga.population * cfg.rollout.n_starts
    np.testing.assert_array_equal(m.unstable, episodes)
    for f in ("best", "mean", "worst", "best_ever"):
        np.testing.assert_array_equal(getattr(m, f), 0.0)
    for path, x in jax.tree_util.tree_flatten_with_path(state)[0]:
        assert np.isfinite(np.asarray(x)).all(), jax.tree_util.keystr(path)
    np.testing.assert_array_equal(state.strategy.fitness, 0.0)  # told the worst E (-0)
    # the best is generation 0's first genome (the prior mean): nothing ever beat E = 0
    np.testing.assert_array_equal(state.best_genome, np.asarray(init.best_genome))


def test_non_finite_genomes_are_contained_and_counted(tiny_evolver):
    """Genomes gone non-finite (a diverged strategy) drive the servos with NaN: those
    episodes, and only those, are unstable and score 0; the rest evolve normally."""
    ev, mx, rep = tiny_evolver
    cfg = ev.cfg
    init = ev.init()
    nan_rows = [3, 5]
    pop = init.strategy.population.at[jnp.array(nan_rows), :7].set(jnp.nan)
    poisoned = init._replace(strategy=init.strategy.replace(population=pop))
    state, m = ev.block(mx, jax.device_put(poisoned, rep), jnp.int32(cfg.ga.generations))
    state, m = jax.device_get(state), jax.device_get(m)
    assert m.unstable[0] == len(nan_rows) * cfg.rollout.n_starts
    assert m.worst[0] == 0.0 and m.best[0] > 0
    for f in m._fields:
        assert np.isfinite(getattr(m, f)).all(), f
    assert np.isfinite(state.best_genome).all() and state.best_fitness > 0
    assert np.isfinite(state.strategy.fitness).all()


# ----------------------------------------------------------------------------- atomic writes under SIGKILL

WRITER = r"""
import sys
from pathlib import Path

import numpy as np

from quadstep.atomic import atomic_write

target, use_atomic = Path(sys.argv[1]), sys.argv[2] == "atomic"
big = np.arange(3_000_000, dtype=np.float32)  # 12 MB: a write takes a while
i = 0
while True:
    i += 1
    arrays = {"i": np.int64(i), "x": big + i}
    if use_atomic:
        atomic_write(target, lambda fh: np.savez(fh, **arrays))
    else:
        np.savez(target, **arrays)
"""


def _whole(path: Path) -> bool:
    """The file reads back in full and is self-consistent."""
    try:
        with np.load(path, allow_pickle=False) as z:
            i, x = int(z["i"]), z["x"]
        return x.shape == (3_000_000,) and x[0] == i and x[-1] == 2_999_999 + i
    except Exception:
        return False


def _kill_writer_at_random(tmp_path, mode: str, trials: int, rng: random.Random) -> list[bool]:
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    whole = []
    for k in range(trials):
        target = tmp_path / f"{mode}-{k}.npz"
        p = subprocess.Popen([sys.executable, str(script), str(target), mode], cwd=ROOT)
        try:
            deadline = time.monotonic() + 60
            while not target.exists() and time.monotonic() < deadline:  # a first file, then kill later
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, 0.4))
        finally:
            p.send_signal(signal.SIGKILL)
            p.wait()
        whole.append(_whole(target))
    return whole


def test_a_checkpoint_write_killed_at_any_instant_leaves_a_whole_file(tmp_path):
    """SIGKILL a process writing 12 MB checkpoints in a loop at random instants: with the
    atomic writer every file left reads back whole.  The control, np.savez straight to
    the target, is torn by the same kills: the test can tell."""
    rng = random.Random(11)
    atomic = _kill_writer_at_random(tmp_path, "atomic", 8, rng)
    direct = _kill_writer_at_random(tmp_path, "direct", 8, rng)
    print(f"\natomic writer: {sum(atomic)}/8 whole after SIGKILL; direct np.savez: {sum(direct)}/8 whole")
    assert all(atomic)
    assert not all(direct), "the control never tore: the kills missed the writes"
    # the temporaries a kill leaves are cleaned up, and only they
    from quadstep import atomic

    left = sorted(tmp_path.glob(".*.tmp-*"))
    kept = sorted(p for p in tmp_path.iterdir() if p not in left)
    assert sorted(atomic.remove_temporaries(tmp_path)) == left
    assert sorted(tmp_path.iterdir()) == kept


def test_signals_in_the_loop_are_deferred_and_a_second_one_aborts():
    """What Ctrl-C does between blocks: noted, not raised; a second one raises at once;
    the handlers are restored afterwards.  SIGTERM is treated alike (exit 143)."""
    from quadstep.errors import Interrupted
    from quadstep.runs import lifecycle

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with lifecycle.deferred_signals() as caught:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # Python runs the handler between bytecodes
        assert caught == [signal.SIGTERM]
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    e = Interrupted(Path("runs/x"), 4, 12, signal.SIGTERM)
    assert e.exit_code == 143 and "resume=runs/x" in str(e)


STOP_IN_A_FINALIZER = """
import os, signal, time
from quadstep.cli import common as _cli

_cli.stop_on_signals()


class Finalized:
    def __del__(self):  # the signal's handler runs in here: Python ignores what it raises
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)


try:
    Finalized()
    time.sleep(5)
    print("slept through the stop")
except KeyboardInterrupt:
    print("stopped", _cli.stop_code())
    time.sleep(1)  # the repeats have ended: nothing more is raised
    print("quiet")
"""


def test_a_stop_that_lands_in_a_finalizer_is_raised_again():
    """A SIGTERM whose KeyboardInterrupt Python swallows (raised in a ``__del__`` or a gc
    callback, as jax's is during start-up) still stops the command, with 143."""
    p = subprocess.run(
        [sys.executable, "-c", STOP_IN_A_FINALIZER], capture_output=True, text=True, timeout=60
    )
    assert p.stdout.split("\n")[:2] == ["stopped 143", "quiet"], (p.stdout, p.stderr)
    assert p.stderr == ""  # the swallowed one is not printed as a traceback


STOP_AT_EXIT = """
import os, signal, time
from quadstep.cli import common as _cli

_cli.stop_on_signals()


class Finalized:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)


Finalized()  # a stop swallowed, not yet raised again
for sig in (signal.SIGALRM, signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, signal.SIG_DFL)  # as Python's finalisation does
time.sleep(1.0)  # several repeat periods
print("exited cleanly")
"""


def test_a_pending_stop_cannot_kill_the_process_once_python_restores_the_handlers():
    """The stop's repeats send no OS signal: a process exiting with a stop pending (Python
    restores the default handlers as it finalises) is not killed by SIGALRM (rc -14)."""
    p = subprocess.run([sys.executable, "-c", STOP_AT_EXIT], capture_output=True, text=True, timeout=60)
    assert (p.returncode, p.stdout) == (0, "exited cleanly\n"), (p.returncode, p.stdout, p.stderr)


STOP_IN_AN_IMPORT = """
import importlib, os, signal, time

train = importlib.import_module("quadstep.cli.train")


class Finalized:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)


def start_up(argv):
    Finalized()  # the stop is swallowed, as in a C extension's initialisation, which then fails
    raise ImportError("initialization failed")


train._main = start_up
print("rc", train.main([]))
"""


def test_a_stop_that_lands_in_an_extension_s_import_ends_as_a_stop_not_a_traceback():
    """A SIGTERM while a C extension initialises (mujoco's, measured: 1 in 30 early SIGTERMs
    under load) comes out as that import's ImportError: the command ends as stopped, 143."""
    p = subprocess.run([sys.executable, "-c", STOP_IN_AN_IMPORT], capture_output=True, text=True, timeout=60)
    assert (p.stdout, p.stderr) == ("rc 143\n", "interrupted\n"), (p.stdout, p.stderr)


A_COMMAND_S_ENDINGS = """
import errno, os, signal, time
from quadstep.cli import common as _cli


def full_disk(argv):
    raise OSError(errno.ENOSPC, "No space left on device", "runs/x/video.mp4")


class Finalized:
    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)


def stopped_while_writing(argv):
    Finalized()  # a stop swallowed; the write it interrupted fails
    raise OSError(errno.EINTR, "Interrupted system call")


def bug(argv):
    raise ValueError("a bug")


print("rc", _cli.run_main(full_disk, [], io_hint="free some space"))
print("rc", _cli.run_main(stopped_while_writing, [], interrupted="stopped"))
try:
    _cli.run_main(bug, [])
except ValueError:
    print("raised")
"""


def test_a_command_ends_with_an_error_line_a_stop_code_or_the_bug_s_traceback():
    """``_cli.run_main``, every command's ``main``: an OSError is one ``error:`` line and
    exit 1; an OSError that a stop caused is the stop (143), not an I/O error; anything
    else raises."""
    p = subprocess.run(
        [sys.executable, "-c", A_COMMAND_S_ENDINGS], capture_output=True, text=True, timeout=60
    )
    assert p.stdout == "rc 1\nrc 143\nraised\n", (p.stdout, p.stderr)
    assert p.stderr == "error: No space left on device (runs/x/video.mp4); free some space\nstopped\n"


# ----------------------------------------------------------------------------- the real CLI, killed and resumed


def tiny(generations: int) -> list[str]:
    """The CLI arguments of a tiny run (tiny_cfg's shapes, so compiled once per session),
    without the success check (tests/test_until_success.py covers its stop and resume; here
    it would only add its native episodes to each of the many runs)."""
    return [
        "--no-until-success",
        "--population", "8",
        "--generations", str(generations),
        *TINY_SETS,
        "--seed", "5",
        *OPTIONS,
    ]  # fmt: skip


OPTIONS = ["--no-plots", "--no-video", "--checkpoint-every", "1"]
"""Run options (not config): --resume is given them again."""
WALL_CLOCK = rundir.WALL_FIELDS
"""metrics.csv columns that are timings, excluded from the bit-for-bit comparison."""
LOOP_S = 0.6
"""Kills in the loop come within this many seconds after the process's first checkpoint
(a tiny block of 2 generations takes about 0.1-0.2 s here)."""
FINAL_S = 4.0
"""Kills in the final evaluation come within this many seconds after best.npz (it takes
10-20 s: compiling the analysis rollout, the held-out episodes)."""
STARTUP_S = 20.0
"""Kills at start-up come within this many seconds of the launch (importing jax and MJX,
reading the checkpoint, tracing and compiling the block: 15-30 s here)."""
EARLY_S = 3.0
"""Kills "early" come within this many seconds of the launch: importing jax and MJX, before
the run directory is touched or just as it is made."""


def _launch(args, cache_dir, log: Path) -> subprocess.Popen:
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir, PYTHONUNBUFFERED="1")
    env.pop("XLA_FLAGS", None)  # the CLI sets its own device count
    return subprocess.Popen(
        [sys.executable, "-m", "quadstep.train", *args],
        cwd=ROOT, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def _wait(p: subprocess.Popen, until, timeout: float = 600) -> bool:
    """Poll until ``until()`` holds (True) or the process exits first (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if until():
            return True
        if p.poll() is not None:
            return bool(until())
        time.sleep(0.01)
    raise TimeoutError("the training process took too long")


def _sleep(p: subprocess.Popen, seconds: float) -> None:
    """Sleep, but no longer than the process lives."""
    end = time.monotonic() + seconds
    while time.monotonic() < end and p.poll() is None:
        time.sleep(min(0.01, max(end - time.monotonic(), 0)))


def _newest(out: Path) -> int:
    found = checkpoint.listing(out)
    return found[0][0] if found else -1


def _written_since(path: Path, since: float) -> bool:
    return path.is_file() and path.stat().st_mtime >= since


def _new_checkpoint(out: Path, since: float) -> int:
    """The newest checkpoint written since ``since`` (time.time()), or -1."""
    return max((g for g, p in checkpoint.listing(out) if _written_since(p, since)), default=-1)


def _landed(out: Path, since: float) -> str:
    """Where a process launched at ``since`` is, judged by what it has written."""
    if _written_since(out / "best.npz", since):
        return "final evaluation"
    g = _new_checkpoint(out, since)
    if g >= 0:
        return f"loop (its newest checkpoint: generation {g})"
    return "startup (nothing written yet)"


class _Reference:
    """An uninterrupted run, launched in the background: it shares the two cores with the
    interrupted one instead of running before it.  ``wait()`` gives its run directory."""

    def __init__(self, out: Path, cache_dir: str, generations: int):
        self.out, self.log = out, out.parent / f"{out.name}-log.txt"
        self.p = _launch([*tiny(generations), "--out", str(out)], cache_dir, self.log)

    def wait(self) -> Path:
        self.p.wait(timeout=900)
        assert self.p.returncode == 0, self.log.read_text()[-3000:]
        return self.out

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def _interrupt_and_resume(tmp_path, cache_dir, generations, plan, seed):
    """Run a tiny run, interrupting it per plan and resuming after each, until it ends.

    plan: (signal, phase) pairs; phase "startup" (a moment of the first STARTUP_S s),
    "loop" (after the process's first checkpoint) or "final" (after best.npz).
    Stops early once a process ends by itself (finished, or an error).  Returns (out, trials)."""
    rng = random.Random(seed)
    out = tmp_path / "run"
    trials = []
    for k, (sig, phase) in enumerate([*plan, (None, "to the end")]):
        if trials and trials[-1]["rc"] not in (-signal.SIGKILL, 128 + signal.SIGINT, 128 + signal.SIGTERM):
            break  # finished (0) or refused (2): nothing left to interrupt
        fresh = not (out / "config.json").is_file()
        # --resume takes the run's config and seed from RUN_DIR; run options are given again
        args = (
            [*tiny(generations), "--out", str(out), "--overwrite"]
            if fresh
            else ["--resume", str(out), *OPTIONS]
        )
        log = tmp_path / f"log-{k}.txt"
        t0, since = time.monotonic(), time.time()
        before = _newest(out)
        p = _launch(args, cache_dir, log)
        landed = "-"
        if sig is None:
            p.wait(timeout=600)
        else:
            if phase in ("startup", "early"):
                # "early" SIGTERM: once the command's handler is in (it is its first statement)
                low = 0.5 if sig == signal.SIGTERM else 0.0
                _sleep(p, rng.uniform(low, STARTUP_S if phase == "startup" else EARLY_S))
            elif phase == "loop":  # once this process has checkpointed, within the loop's span
                _wait(p, lambda t=since: _new_checkpoint(out, t) >= 0)
                _sleep(p, rng.uniform(0, LOOP_S / 2 if sig == signal.SIGINT else LOOP_S))
            elif phase == "final":  # early in the final evaluation
                _wait(p, lambda t=since: _written_since(out / "best.npz", t))
                _sleep(p, rng.uniform(0, FINAL_S))
            landed = _landed(out, since) if p.poll() is None else "it had already exited"
            p.send_signal(sig)
            p.wait(timeout=600)
        trials.append(
            {
                "signal": sig.name if sig else None,
                "phase": phase,
                "fresh": fresh,
                "landed": landed,
                "resumed_from": before,
                "newest_after": _newest(out),
                "rc": p.returncode,
                "s": round(time.monotonic() - t0, 1),
                "log": log.read_text(),
            }
        )
    print(
        f"\n{len(plan)} interruptions planned, then run to the end ({generations} generations, seed {seed}):"
    )
    for t in trials:
        print(
            f"  {t['signal'] or 'none':7s} {t['phase']:10s} landed: {t['landed']:45s} rc {t['rc']:4d} "
            f"checkpoint {t['resumed_from']:3d} -> {t['newest_after']:3d} ({t['s']} s)"
        )
    return out, trials


def _metrics(out: Path, skip: tuple[str, ...] = ()) -> list[dict]:
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    return [{k: v for k, v in r.items() if k not in (*WALL_CLOCK, *skip)} for r in rows]


def _assert_same_run(out: Path, ref: Path, generations: int, skip: tuple[str, ...] = ()):
    """Bit for bit: metrics.csv (but its wall-clock columns and ``skip``), best.npz,
    best_history.npz, summary.json (but its timings), and the final checkpoint's state."""
    assert _metrics(out, skip) == _metrics(ref, skip)
    assert len(_metrics(out)) == generations
    for name in ("best.npz", "best_history.npz"):
        with np.load(out / name) as a, np.load(ref / name) as b:
            assert a.files == b.files
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (out, ref))
    sa.pop("run"), sb.pop("run")
    assert sa == sb
    ca, _ = checkpoint.read(checkpoint.path_for(out, generations))
    cb, _ = checkpoint.read(checkpoint.path_for(ref, generations))
    keep = lambda z: {k: v for k, v in z.items() if not k.endswith((*WALL_CLOCK, *skip))}  # noqa: E731
    ca, cb = keep(ca), keep(cb)
    assert ca.keys() == cb.keys()
    for k in ca:
        np.testing.assert_array_equal(ca[k], cb[k], err_msg=k)


GENERATIONS = 12


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory, cache_dir):
    """SIGKILL and SIGTERM at start-up, SIGINT and SIGKILL in the loop, SIGTERM in the final
    evaluation, resumed (or started again) after each; and the uninterrupted run beside it:
    (out, trials, reference).  (SIGKILL in the final evaluation: the slow test below.)"""
    tmp = tmp_path_factory.mktemp("faults")
    ref = _Reference(tmp / "reference", cache_dir, GENERATIONS)
    try:
        plan = [
            (signal.SIGKILL, "early"),
            (signal.SIGTERM, "early"),
            (signal.SIGINT, "loop"),
            (signal.SIGKILL, "loop"),
            (signal.SIGTERM, "final"),
        ]
        out, trials = _interrupt_and_resume(tmp, cache_dir, GENERATIONS, plan, seed=2026)
        yield out, trials, ref
    finally:
        ref.close()


def test_a_kill_at_start_up_leaves_a_run_that_starts_or_resumes(interrupted):
    """Killed while importing or setting up: no checkpoint, and the next launch carries on
    (a fresh start where nothing was written, a resume where config.json was)."""
    out, trials, _ = interrupted
    t = trials[0]
    assert t["signal"] == "SIGKILL" and t["rc"] == -signal.SIGKILL, t["log"][-2000:]
    assert t["landed"].startswith("startup") and t["newest_after"] == -1, t["landed"]
    assert trials[1]["resumed_from"] == -1  # the next launch had no checkpoint to start from


def test_sigterm_at_start_up_and_in_the_final_evaluation_stops_cleanly(interrupted):
    """Every phase stops with 143 and a line, no traceback: at start-up (nothing to resume yet,
    or a run to resume), in the final evaluation (resume with the shell-quoted command)."""
    out, trials, _ = interrupted
    for t in (trials[1], trials[4]):
        assert t["signal"] == "SIGTERM" and t["rc"] == 143, (t["landed"], t["log"][-2000:])
        assert "interrupted" in t["log"] and "Traceback" not in t["log"], t["log"][-2000:]
    assert trials[1]["landed"].startswith("startup")
    assert trials[4]["landed"] == "final evaluation"
    assert f"resume with: python -m quadstep.train --resume {out}" in trials[4]["log"]


def test_ctrl_c_finishes_the_block_checkpoints_and_says_how_to_resume(interrupted):
    out, trials, _ = interrupted
    t = trials[2]
    assert t["signal"] == "SIGINT" and t["rc"] == 130, t["log"][-2000:]
    assert f"resume with: python -m quadstep.train --resume {out}" in t["log"]
    if "interrupted at generation" in t["log"]:  # it landed in the loop: a checkpoint at that generation
        g = int(t["log"].split("interrupted at generation ")[1].split("/")[0])
        assert 0 < g <= GENERATIONS and t["newest_after"] == g
    assert "Traceback" not in t["log"]


def test_killed_runs_resume_to_the_uninterrupted_result(interrupted):
    out, trials, ref = interrupted
    assert [t["rc"] for t in trials] == [-signal.SIGKILL, 143, 130, -signal.SIGKILL, 143, 0], [
        t["landed"] for t in trials
    ]
    # the kills landed where the plan put them: in the loop (or just after it), in the final evaluation
    assert trials[3]["landed"].startswith("loop") or trials[3]["landed"] == "final evaluation"
    assert trials[4]["landed"] == "final evaluation"
    assert "every generation is done" in trials[5]["log"]  # the last resume had nothing left to evolve
    run = json.loads((out / "run.json").read_text())
    assert len(run["resumes"]) == sum(not t["fresh"] for t in trials) >= 3 and run["finished"]
    _assert_same_run(out, ref.wait(), GENERATIONS)


def test_a_finished_run_extended_with_more_generations_is_the_longer_run(
    interrupted, tmp_path, cache_dir, capsys
):
    """--resume RUN --generations N: a run of 7 generations (its last block half masked),
    extended to 12, ends bit for bit as the run started with 12."""
    _, _, ref = interrupted
    out = tmp_path / "run"
    short = [*tiny(7), "--out", str(out)]
    p = _launch(short, cache_dir, tmp_path / "short.txt")
    assert p.wait(timeout=600) == 0, (tmp_path / "short.txt").read_text()[-2000:]
    p = _launch(
        ["--resume", str(out), "--generations", str(GENERATIONS), *OPTIONS], cache_dir, tmp_path / "x.txt"
    )
    p.wait(timeout=600)
    log = (tmp_path / "x.txt").read_text()
    assert p.returncode == 0, log[-2000:]
    assert f"extending {out} from 7 to {GENERATIONS} generations" in log
    assert json.loads((out / "config.json").read_text())["ga"]["generations"] == GENERATIONS
    # the success check ran after the short run's last (masked) block, so its validation
    # rate sits on row 6, not on the block's row 7: a record of the check, not of evolution
    _assert_same_run(out, ref.wait(), GENERATIONS, skip=("validation_success",))
    # and it cannot be shortened again, nor resumed with another setting (refused in this
    # process: the command's own code path, without a second jax start-up)
    from quadstep.cli import train as train_cli

    for args, says in (
        (["--generations", "4"], "extended, not shortened"),
        (["--set", "ga.mutation_std=0.1"], "ga.mutation_std"),
    ):
        capsys.readouterr()
        assert train_cli.main(["--resume", str(out), *args, "--cache-dir", ""]) == 2
        assert says in capsys.readouterr().err


@pytest.mark.slow
def test_twenty_kills_at_random_moments_then_the_same_result(tmp_path, cache_dir):
    """Twenty SIGKILLs at seeded random moments of a 90-generation run, across every phase:
    seventeen drawn from "early" (importing), "startup" (up to compiling) and "loop", then
    three in the final evaluation; resumed after each, it ends bit for bit as the run never
    stopped."""
    generations = 90
    ref = _Reference(tmp_path / "reference", cache_dir, generations)
    try:
        rng = random.Random(7)
        plan = [(signal.SIGKILL, rng.choice(["early", "startup", "loop", "loop"])) for _ in range(17)]
        plan += [(signal.SIGKILL, "final")] * 3
        out, trials = _interrupt_and_resume(tmp_path, cache_dir, generations, plan, seed=7)
        assert trials[-1]["rc"] == 0, trials[-1]["log"][-2000:]
        assert [t["rc"] for t in trials[:-1]] == [-signal.SIGKILL] * 20, [t["landed"] for t in trials]
        phases = {t["landed"].split(" ")[0] for t in trials[:-1]}
        assert {"startup", "loop", "final"} <= phases, phases
        _assert_same_run(out, ref.wait(), generations)
    finally:
        ref.close()
