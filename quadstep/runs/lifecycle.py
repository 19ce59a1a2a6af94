"""A run's life, in the steps ``train`` and ``sweep`` both take, none of which writes before
the run is known to start.

``setup`` (the config, the seed, the MJCF, the devices, a memory estimate, the compiled
generation's pieces), ``plan`` (a fresh run directory checked, or the run to resume read and
checked: its config, seed, devices and newest checkpoint; a multi-process run's on process
0, shared), then ``begin`` (the first writes: the directory made and locked, a replaced
run's files cleared, run.json, config.json, metrics.csv), ``Progress.after_block`` after each
compiled block (its metrics rows, the best-so-far history, the stop at success's check,
checkpoints, progress) and ``finish`` (the champion, best.npz, the final judgement,
summary.json, run.json "finished").  The run directory is locked (``rundir.lock``) from the
first moment it exists to the end.  What each file holds: ``quadstep.runs.rundir``.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils

from quadstep import config as config_mod
from quadstep import constants as C
from quadstep import devices, distributed, engines
from quadstep.errors import QuadstepError, RunError
from quadstep.evolve import curriculum
from quadstep.evolve import generation as evolve
from quadstep.model import rollout
from quadstep.model import world as world_mod
from quadstep.runs import champion, checkpoint, judgement, memory, progress, rundir, until_success, warm


@dataclass
class Setup:
    """What a run is made of, built and checked before the run directory is touched."""

    cfg: Any
    seed: int
    out: Path
    world: Any
    evolver: Any
    batch: Any
    replicated: Any
    n_dev: int
    every: int
    keep: int
    cfg_dict: dict
    versions: dict
    started: float  # time.time() when the command began (elapsed_s counts from it)


def setup(cfg, seed: int, out: Path, n_devices, checkpoint_every, keep, started: float) -> Setup:
    if not isinstance(cfg, config_mod.Config):
        raise RunError(f"cfg={cfg!r:.60}: give a quadstep Config (quadstep.default_config(), or config.load)")
    config_mod.validate(cfg)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= C.SEED_MAX:
        raise RunError(f"seed={seed!r}: a seed is an integer from 0 to {C.SEED_MAX} (2**32 - 1)")
    for name, n in (("checkpoint_every", checkpoint_every), ("keep_checkpoints", keep)):
        if n is None and name == "checkpoint_every":
            continue
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise RunError(f"{name}={n!r}: must be >= 1 (an integer)")
    world = world_mod.load(cfg.world)  # before touching out: a bad MJCF writes nothing
    engine = engines.resolve(cfg.rollout.engine)
    batch, replicated = evolve.shardings(engine, n_devices)
    n_dev = 1 if batch is None else batch.mesh.size
    episodes = cfg.ga.population * cfg.rollout.n_starts
    if engine == "native" and cfg.ga.population % n_dev:  # one device per process: its share of genomes
        raise RunError(
            f"ga.population={cfg.ga.population} does not split over {n_dev} processes; make it a multiple of {n_dev}"
        )
    if episodes % n_dev:
        raise RunError(
            f"population x starts = {episodes} episodes do not split over {n_dev} devices; "
            f"make it a multiple of {n_dev} (or pass n_devices=1)"
        )
    memory.check_memory(cfg, world, engine)
    evolver = evolve.Evolver(world, cfg, seed, sharding=batch, replicated=replicated, engine=engine)
    every = checkpoint_every or cfg.ga.block
    return Setup(
        cfg, seed, out, world, evolver, batch, replicated, n_dev, every, keep,
        config_mod.to_dict(cfg), rundir.versions(), started,
    )  # fmt: skip


@dataclass
class Start:
    """Where the run begins: its run.json, the checkpoint it resumes from (or None), the
    metrics rows and best-so-far history so far, the fresh state of generation 0;
    stopped: the checkpoint is of a run that had stopped at success (until_success);
    config_changed: the resume changes config.json (``config.RESUMABLE`` keys)."""

    meta: dict
    ckpt: checkpoint.Checkpoint | None = None
    resumed: bool = False
    finished: bool = False
    stopped: bool = False
    fresh: Any = field(default=None, repr=False)
    overwrite: bool = False
    init: Any = field(default=None, repr=False)  # a warm start's ``warm.Init``
    config_changed: bool = False
    metrics: list = field(default_factory=list, repr=False)
    history: list = field(default_factory=list, repr=False)


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def plan(
    s: Setup, resume: bool, overwrite: bool, argv: list[str], log: progress.Reporter, init: Any = None
) -> Start:
    """What the run starts from, read and checked without writing anything: a fresh run
    directory (warm-started from the run ``init``, if given: ``quadstep.runs.warm``), or the
    run to resume in it (a multi-process run: ``_shared_start``)."""
    fresh = s.evolver.init()
    if distributed.process_count() > 1:
        return _shared_start(s, fresh, resume, overwrite, argv, log, init)
    return _plan_here(s, fresh, resume, overwrite, argv, log, init)


def _plan_here(
    s: Setup, fresh, resume: bool, overwrite: bool, argv: list[str], log, init: Any = None
) -> Start:
    if s.out.is_dir() and rundir.restore(s.out):
        log(f"{s.out}: put back the run that a replacing run (overwrite) had set aside before it failed")
    if resume:
        if init is not None:
            raise RunError(f"init_from={init}: a resume continues from its own checkpoints; drop init_from")
        return _resume(s, fresh, argv, log)
    warm_start = None
    if init is not None:
        warm_start = warm.read(init, s.cfg, s.evolver.population_based)
        fresh = s.evolver.init(warm_start.genomes)
    rundir.check_target(s.out, overwrite)
    devs = s.evolver.mesh_devices() or jax.local_devices()[:1]
    meta = {
        "seed": s.seed,
        "argv": argv,
        "versions": s.versions,
        "devices": [str(d) for d in devs],
        # a run's times compare only with runs of the same CPU model and cores
        "machine": {"cpu": devices.cpu_model(), "cores": devices.cpu_count()},
        "engine": s.evolver.engine,
        "started": now(),
        "episode_steps": rollout.n_steps(s.cfg),
    }
    if warm_start is not None:
        meta["init_from"] = warm_start.record
        log(f"warm start: generation 0 from the {warm_start.record['from']} of {warm_start.record['run']}")
    return Start(meta, fresh=fresh, overwrite=overwrite, init=warm_start)


def _shared_start(
    s: Setup, fresh, resume: bool, overwrite: bool, argv: list[str], log, init: Any = None
) -> Start:
    """A multi-process run's start: process 0 plans it (reading ``out`` as one process would)
    and the others take its verdict and its state; they never read or write ``out``."""
    layout = distributed.layout()
    start, error = None, None
    if distributed.is_main():
        try:
            start = _plan_here(s, fresh, resume, overwrite, argv, log, init)
            start.meta["processes"] = layout
        except QuadstepError as e:
            error = e
    why = distributed.share("start-error", None if error is None else str(error))
    if why is not None:
        distributed.finished()  # every process refuses alike: none is lost to the others
    if error is not None:
        raise error
    if why is not None:  # process 0's reason
        raise RunError(f"process 0 refused the run: {why}")
    flags = {"finished": start.finished, "stopped": start.stopped} if start is not None else {}
    flags = distributed.share("start", flags)
    if start is None:
        start = Start({}, fresh=fresh, resumed=resume, **flags)
    if not start.finished:  # process 0's state to begin from (a checkpoint's, or generation 0's)
        mine = evolve.strongly_typed(start.ckpt.state) if start.ckpt else start.fresh
        start.fresh = multihost_utils.broadcast_one_to_all(mine, is_source=distributed.is_main())
        start.ckpt = start.ckpt if distributed.is_main() else None
    return start


def begin(s: Setup, start: Start, held: contextlib.ExitStack) -> None:
    """The first writes: the run directory (made and locked if new; a replaced run's files
    cleared), run.json, config.json, metrics.csv."""
    if not s.out.is_dir():
        s.out.mkdir(parents=True)
        held.enter_context(rundir.lock(s.out))
    if start.resumed:
        rundir.remove_temporaries(s.out)
        if start.config_changed:
            rundir.write_config(s.out, s.cfg_dict)
    else:
        rundir.check_target(s.out, start.overwrite)  # again, now that the directory is ours
        rundir.set_aside(s.out)  # a replaced run waits there until the new one's first block is done
        if start.init is not None:  # before run.json: a resume reads it
            rundir.write_init(s.out, start.init.genomes)
        # run.json (with the seed) before config.json: a directory with a config.json can be resumed
        rundir.write_meta(s.out, start.meta)
        rundir.write_config(s.out, s.cfg_dict)
    rundir.write_metrics(s.out, start.metrics)
    rundir.write_meta(s.out, start.meta)


@contextlib.contextmanager
def replacing(outs: list[Path]) -> Iterator[None]:
    """Around ``begin`` and the first block: if anything fails (an error, a signal, running out
    of memory) before a run's first block is done, the run that ``begin`` set aside in its
    directory is put back as it was.  (A process killed outright leaves it aside; the next
    command on the directory puts it back: ``_plan_here``.)"""
    try:
        yield
    except BaseException:
        for out in outs:
            with contextlib.suppress(OSError):  # then the next command puts it back
                rundir.restore(out)
        raise


def _resume(s: Setup, fresh, argv: list[str], log: progress.Reporter) -> Start:
    saved = rundir.open_run(s.out)
    if "init_from" in saved.meta:  # a warm start's generation 0, as it began
        fresh = s.evolver.init(rundir.read_init(s.out, s.cfg.ann.n_genes))
    # rollout.engine is compared as resolved, below: "auto" and the engine it stands for agree
    ignore = (*config_mod.RESUMABLE, "rollout.engine")
    was_cfg = config_mod.to_dict(saved.cfg)
    diff = config_mod.diff(was_cfg, s.cfg_dict, ignore=ignore)
    if diff:
        raise RunError(
            f"resume={s.out}: these settings differ from the run's config.json (run != given): "
            f"{'; '.join(diff[:5])}; drop them to resume (only ga.generations, which extends the run, "
            f"and the stop at success's {', '.join(config_mod.STOP_FIELDS)} may change), or start a "
            "new run in another out="
        )
    changed = config_mod.diff(was_cfg, s.cfg_dict, ignore=("rollout.engine",))
    if saved.seed != s.seed:
        raise RunError(f"resume={s.out}: the run has seed {saved.seed}, not {s.seed}; drop seed=")
    meta, total = saved.meta, s.cfg.ga.generations
    made_with = meta.get("engine", "mjx")  # runs from before the native engine are MJX runs
    if made_with != s.evolver.engine:
        raise RunError(
            f"resume={s.out}: the run was trained with the {made_with} engine, this one would use "
            f"{s.evolver.engine} (rollout.engine={s.cfg.rollout.engine!r}); the engines' physics differ "
            f"in the last bits, so resume it with rollout.engine={made_with!r}"
        )
    made_on = len(meta.get("devices", [])) or s.n_dev
    if made_on != s.n_dev:
        raise RunError(
            f"resume={s.out}: the run was made on {made_on} devices, this process shards over "
            f"{s.n_dev}; float32 results depend on the layout, so resume it with n_devices={made_on}"
        )
    ck = checkpoint.latest(s.out, fresh, s.cfg_dict, s.seed, s.versions, warn=log)
    if ck is not None and ck.generation > total:
        raise RunError(
            f"resume={s.out}: the run is at generation {ck.generation}, past ga.generations={total}; "
            "a run can be extended, not shortened below what it has done"
        )
    # a stop holds only if the rows' checks (made with the checkpoint's config) reached the new
    # bar too: a lower ga.stop_rate must not turn a check whose later stages never ran into a stop
    ck_cfg = (
        config_mod.from_saved_dict(ck.meta["config"]) if ck is not None and "config" in ck.meta else saved.cfg
    )
    stopped = ck is not None and all(until_success.stopped(c, ck.metrics) for c in (s.cfg, ck_cfg))
    done = ck is not None and (ck.generation >= total or stopped)
    if meta.get("finished") and done and _summary_readable(s.out):
        how = ", stopped at success" if stopped else ""
        log(f"{s.out} holds a finished run (generation {ck.generation}{how}); nothing to resume")
        return Start(meta, ck, resumed=True, finished=True, stopped=stopped)
    if ck is not None and not stopped and until_success.stopped(ck_cfg, ck.metrics):
        log(f"continuing {s.out} past its stop at success (generation {ck.generation})")
    was = rundir.saved_generations(s.out)
    if was != total and not stopped:
        log(f"{'extending' if total > was else 'shortening'} {s.out} from {was} to {total} generations")
        meta.setdefault("extended", []).append({"from": was, "to": total, "time": now()})
    at = ck.generation if ck else 0
    meta.setdefault("resumes", []).append(
        {"generation": at, "argv": argv, "devices": meta.get("devices"), "time": now(), "changed": changed}
    )
    meta.pop("finished", None)
    if ck is not None and ck.history is not None:
        history = ck.history  # a missing or damaged best_history.npz is rebuilt from the checkpoint
    else:
        history = rundir.read_history(s.out, before=at) if at else []
    metrics = list(ck.metrics) if ck else []
    return Start(meta, ck, resumed=True, fresh=fresh, metrics=metrics, history=history, stopped=stopped,
                  config_changed=bool(changed))  # fmt: skip


def _summary_readable(out: Path) -> bool:
    """summary.json is there and parses: a run whose summary is damaged redoes its final stage."""
    try:
        return rundir.read_summary(out) is not None
    except RunError:
        return False


@contextlib.contextmanager
def deferred_signals(signums: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[list[int]]:
    """Within the block, SIGINT/SIGTERM are noted (in the yielded list), not raised: the
    generations in flight finish and the loop checkpoints and stops.  A second one
    raises KeyboardInterrupt at once.  Only the main thread can install handlers."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def note(signum, frame):
        if caught:
            raise KeyboardInterrupt
        caught.append(signum)

    old = {sig: signal.signal(sig, note) for sig in signums}
    try:
        yield caught
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def initial(s: Setup, start: Start) -> Any:
    """The state to start from, placed on the devices."""
    put = (lambda x: jax.device_put(x, s.replicated)) if s.replicated is not None else (lambda x: x)
    if distributed.process_count() > 1:  # process 0's state, as every process received it
        return put(jax.device_get(start.fresh))
    state = evolve.strongly_typed(start.ckpt.state) if start.ckpt else start.fresh
    return put(state)


class Progress:
    """The host side of the generation loop: metrics rows, the best-so-far history,
    checkpoints and progress, after each compiled block."""

    def __init__(self, s: Setup, metrics: list[dict], history: rundir.History, last_ckpt: int,
                 writes: bool = True):  # fmt: skip
        self.s, self.metrics, self.history, self.last_ckpt = s, metrics, history, last_ckpt
        self.writes = writes  # False on a multi-process run's processes other than 0
        # elapsed_s goes on from the last row a resumed run recorded (a killed part's rest is lost)
        before = metrics[-1].get("elapsed_s", 0.0) if metrics else 0.0
        self.elapsed_before = before if isinstance(before, int | float) else 0.0
        self.steps_per_gen = rollout.env_steps_per_generation(s.cfg)
        self.gen_walls: list[float] = []
        self.check_s = 0.0  # seconds in the until_success checks (not in wall_s)
        self.n = 0
        self.stage = until_success.stage_at(s.cfg, metrics)  # the curriculum stage of the next block

    def record(self, m, wall: float, writer, validation: float | None = None) -> None:
        """Append the block's rows (metrics.csv, the history of best-so-far genomes);
        validation: the block's validation success rate (its last row), if checked."""
        cfg = self.s.cfg
        self.n = n = min(cfg.ga.block, cfg.ga.generations - int(m.generation[0]))
        per_gen = wall / n
        self.gen_walls.append(per_gen)
        elapsed = self.elapsed_before + time.time() - self.s.started
        for j in range(n):
            row = m.row(j)
            last = j == n - 1
            row.update(
                stage=self.stage,
                validation_success=round(validation, 4) if validation is not None and last else np.nan,
                wall_s=round(per_gen, 4),
                env_steps_per_s=round(self.steps_per_gen / per_gen),
                elapsed_s=round(elapsed - (n - 1 - j) * per_gen, 2),
            )
            if self.writes:
                writer.writerow(row)
            before = self.metrics[-1] if self.metrics else {}
            same_stage = bool(before) and until_success.row_stage(before) == self.stage  # new: no record yet
            if row["best"] > (before["best_ever"] if same_stage else -np.inf):
                self.history.append((row["generation"], np.asarray(m.best_genome[j]), row["best"]))
            self.metrics.append(row)
        if self.writes:
            rundir.write_history(self.s.out, self.history)

    def save(self, state, force: bool) -> None:
        """A checkpoint every ``every`` generations, at the end, and when ``force``d (a signal)."""
        s, gen = self.s, int(state.generation)
        due = force or gen >= s.cfg.ga.generations or gen - self.last_ckpt >= s.every
        if due and not self.writes:
            self.last_ckpt = gen
        elif due:
            checkpoint.save(
                s.out, state, self.metrics, rundir.METRIC_FIELDS, s.cfg_dict, s.seed, s.versions,
                keep=s.keep, history=self.history,
            )  # fmt: skip
            self.last_ckpt = gen

    def report(self, log: progress.Reporter) -> None:
        total, last = self.s.cfg.ga.generations, self.metrics[-1]
        left = (total - last["generation"] - 1) * float(np.median(self.gen_walls))
        log.generations(self.metrics[-self.n :], total, self.steps_per_gen / self.gen_walls[-1], left)

    def after_block(
        self, state: Any, m: Any, wall: float, check: until_success.SuccessCheck | None, fh: Any, writer: Any,
        signalled: Any, log: progress.Reporter, key: str = "check",
    ) -> tuple[bool, int]:  # fmt: skip
        """What follows a compiled block, for this run: the stop at success's check of the new
        state (on process 0; its rate shared as ``key``), the block's rows, a checkpoint when
        due (or forced by a signal or the stop), the progress line, the stop's line.

        wall: the block's seconds.  signalled(): the signal that has come (0: none), asked
        after the check.  Returns (the run stops at success, the signal)."""
        cfg = self.s.cfg
        t = time.perf_counter()
        rate = check(state) if check is not None else None
        rate = distributed.share(key, rate)
        self.check_s += time.perf_counter() - t
        self.record(m, wall, writer, rate)
        if self.writes:
            fh.flush()
        passed = until_success.passed(cfg, self.metrics)  # from the row, as a resume reads it
        succeeded = until_success.stopped(cfg, self.metrics)  # passed at the curriculum's last stage
        signum = signalled()
        self.save(state, force=bool(signum) or passed)
        if self.writes:  # the first block is done: a run this one replaced goes for good
            rundir.drop_aside(self.s.out)
        self.report(log)
        if passed and not succeeded:
            stage, key, values = self.stage, cfg.curriculum.key, curriculum.values(cfg)
            log(
                f"curriculum stage {stage} ({key}={values[stage]}) passed from {rate:.0%} of the check's "
                f"starts after generation {int(state.generation) - 1} "
                f"({self.metrics[-1]['elapsed_s']:.0f} s from the start); stage {stage + 1} "
                f"({key}={values[stage + 1]}) begins from the same population"
            )
        if succeeded:
            sets = f"{cfg.ga.champion_starts} validation" + (
                f" and {cfg.ga.confirm_starts} confirmation" if cfg.ga.confirm_starts else ""
            )
            log(
                f"stopping at success: a candidate succeeds from at least {rate:.0%} of the {sets} "
                f"starts after generation {int(state.generation) - 1} "
                f"({self.metrics[-1]['elapsed_s']:.0f} s from the start)"
            )
        return succeeded, signum


def finish(s: Setup, meta: dict, state, metrics: list[dict], history: rundir.History, run_s: float,
            resume: bool, plots: bool, video: bool, log: progress.Reporter, an=None) -> None:  # fmt: skip
    """Choose the champion, judge it on held-out starts, write best.npz, summary.json, run.json.
    an: the MJX recording engine to judge with (default: one built here; a sweep shares one)."""
    cfg, out = s.cfg, s.out
    meta.setdefault("compile_s", 0.0)
    meta.setdefault("check_s", 0.0)
    an = engines.make(s.world, cfg, name="mjx", record=True) if an is None else an
    log(
        f"choosing the champion: the best-so-far genomes and the last generation's best "
        f"{cfg.ga.champion_candidates}, from {cfg.ga.champion_starts} validation starts"
    )
    rundir.write_history(out, history)  # again: a resumed run may have rebuilt it from its checkpoint
    choice = champion.choose_champion(an, cfg, s.seed, state, history)
    best = choice.pop("best")
    rundir.write_best(out, best, s.seed)
    meta.update(
        run_s=round(run_s + (meta.get("run_s", 0.0) if resume else 0.0), 2),  # a resumed run: both parts
        generations=cfg.ga.generations,
        generations_run=int(state.generation),
        median_env_steps_per_s=round(float(np.median([r["env_steps_per_s"] for r in metrics]))),
    )
    log.close()  # the bar ends here; what follows prints plain lines
    log(
        f"final evaluation: the best genome from {cfg.success.heldout_starts} held-out starts"
        + (", and its video" if video else "")
    )
    summary = judgement.final_evaluation(
        an, s.seed, best, out, metrics if plots else None, video, engine=s.evolver.engine
    )
    summary["champion"] = choice
    summary["until_success"] = success_figures(cfg, metrics)
    if curriculum.enabled(cfg):
        summary["curriculum"] = {
            "key": cfg.curriculum.key,
            "stages": until_success.stage_figures(cfg, metrics),
        }
    if "error" in summary.get("video", {}):
        log(f"warning: {summary['video']['error']}")
    summary["run"] = {
        k: meta[k] for k in ("compile_s", "run_s", "check_s", "median_env_steps_per_s", "generations_run")
    }
    rundir.write_summary(out, summary)
    meta["finished"] = now()
    rundir.write_meta(out, meta)  # last: a run.json with "finished" marks a complete run
    h = summary["heldout"]
    log(
        f"done in {progress.fmt_time(run_s)}: best E {best.fitness:.1f} (generation {best.generation}; "
        f"re-run alone {summary['reevaluation']['fitness']:.1f}), held-out success "
        f"{h['successes']}/{h['starts']}, final distance {h['median_final_distance']:.2f} m "
        f"(started {s.world.start_distance:.2f} m); wrote {out}"
    )


def success_figures(cfg: Any, metrics: list[dict]) -> dict[str, Any]:
    """summary.json's "until_success": whether the run stopped at success, after which
    generation (``success_generation``, a metrics row), when (``time_to_success_s``: that
    row's elapsed_s, from the command's start) and at what validation success rate."""
    on = bool(cfg.ga.until_success)
    stopped = until_success.stopped(cfg, metrics)
    last = metrics[-1] if metrics else {}
    return {
        "enabled": on,
        "stopped": stopped,
        "success_generation": int(last["generation"]) if stopped else None,
        "time_to_success_s": float(last["elapsed_s"]) if stopped else None,
        "validation_success": float(last["validation_success"]) if stopped else None,
    }
