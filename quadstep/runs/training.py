"""One evolution run: check, plan, compile, write, evolve block by block, judge the champion.

``train`` is the whole of it, in named steps, none of which writes before the run is
known to start: ``_setup`` (the config, the seed, the MJCF, the devices, a memory
estimate), ``_plan`` (a fresh run directory checked, or the run to resume read and
checked: its config, seed, devices and newest checkpoint), ``_compile`` (the block of
generations); then ``_begin`` (the first writes: the directory made and locked, a
replaced run's files cleared, run.json, config.json, metrics.csv), ``_evolve`` (the host
loop around the compiled block: metrics, history, checkpoints, progress, signals) and
``_finish`` (the champion, best.npz, the final judgement, summary.json, run.json
"finished").  The run directory is locked (``rundir.lock``) from the first moment it
exists to the end.  What each file holds: ``quadstep.runs.rundir``.

jax is imported inside functions: on CPU, XLA's device count must be set
(``quadstep.devices.configure_host_devices``) before the first import of jax.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from quadstep import __version__, devices, distributed
from quadstep import constants as C
from quadstep.errors import Interrupted, QuadstepError, RunError
from quadstep.runs import checkpoint, progress, rundir, until_success

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.runs.run import Run


def train(
    cfg: Config,
    seed: int = 0,
    out: str | Path | None = None,
    *,
    overwrite: bool = False,
    resume: bool = False,
    checkpoint_every: int | None = None,
    keep_checkpoints: int = checkpoint.KEEP,
    plots: bool = True,
    video: bool = True,
    n_devices: int | None = None,
    log: progress.Reporter | Callable[[str], Any] | str | None = "auto",
    argv: list[str] | None = None,
    started: float | None = None,
    cluster: distributed.Cluster | None = None,
) -> Run | None:
    """Evolve a gait with ``cfg`` and ``seed``, write the run directory ``out``, return the run.

    Args:
      cfg: the config (``quadstep.default_config()``).  seed: every random draw of the run.
      out: the run directory (default ``runs/seed<SEED>-<date-time>``).
      overwrite: replace a run already in ``out``.  resume: continue the run in ``out``
        (same cfg and seed; ``ga.generations`` may grow and the stop at success's fields,
        ``config.STOP_FIELDS``, change) from its newest good checkpoint, bit for bit as if
        it had never stopped.
      checkpoint_every: generations between checkpoints (default: every block of
        ``ga.generations_per_call``); one is always written at the end and on SIGINT or
        SIGTERM, after which ``Interrupted`` is raised.
      keep_checkpoints: checkpoints kept (the newest).
      plots, video: write the PNG plots, and best.mp4 of the champion.
      n_devices: devices to shard each generation's episodes over (default: all).
      log: a ``progress.Reporter``, a mode for one ("auto", "bar", "lines", "quiet"),
        or any callable taking a line of text.
      argv: the command line recorded in run.json (default ``sys.argv``).
      started: ``time.time()`` when the command began (default: this call): the
        metrics' elapsed_s, and so the time to success, count from it.
      cluster: run over several processes (``distributed.Cluster``; None: the layout
        ``srun`` or ``mpirun`` set, else one process). Every process calls ``train`` with the
        same arguments; process 0 writes ``out`` and logs, and n_devices counts per process.

    Returns:
      The finished ``Run`` (``quadstep.load(out)``); on a process other than 0, once process 0
      has finished, the same where it can read ``out``, else None.

    Raises:
      ConfigError, WorldError, RunError, CheckpointError (all ``QuadstepError``) for bad
      input, before anything in ``out`` is written; ``Interrupted`` on a signal.
    """
    from quadstep.runs.run import load

    started = time.time() if started is None else started
    distributed.initialize(cluster)
    main = distributed.is_main()
    if not main:  # process 0 logs for the run
        log = "quiet"
    own_reporter = isinstance(log, str)
    reporter = progress.Reporter(log) if isinstance(log, str) else progress.as_reporter(log)
    out = Path(out) if out is not None else Path(f"runs/seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        setup = _setup(cfg, seed, out, n_devices, checkpoint_every, keep_checkpoints, started)
        try:
            distributed.agree(_agreement(setup, resume, overwrite))
        except RunError:
            distributed.finished()  # every process refuses alike: none is lost to the others
            raise
        with contextlib.ExitStack() as held:
            if main and out.is_dir():  # held for the run's life; a new directory is locked once made
                held.enter_context(rundir.lock(out))
            start = _plan(setup, resume, overwrite, sys.argv if argv is None else argv, reporter)
            if not start.finished:
                _run(setup, start, held, resume, plots, video, reporter)
        distributed.share("finished", True)  # the others wait here for process 0's last write
    except Interrupted:
        distributed.finished()  # every process stops at this signal, each with its own message
        raise
    except BaseException as e:
        distributed.failed(e)
        raise
    finally:
        if own_reporter:
            reporter.close()
    distributed.finished()
    return load(out) if main or (out / rundir.RUN).is_file() else None


def _agreement(s: _Setup, resume: bool, overwrite: bool) -> dict[str, Any]:
    """What every process of a run must be given alike (``distributed.agree``)."""
    flat = {f"{sec}.{k}": v for sec, fields in s.cfg_dict.items() for k, v in fields.items()}
    return {
        **flat,
        "seed": s.seed,
        "versions": s.versions,
        "engine": s.evolver.engine,
        "devices": s.n_dev,
        "resume": resume,
        "overwrite": overwrite,
    }


def _run(s: _Setup, start: _Start, held: contextlib.ExitStack, resume: bool, plots: bool, video: bool,
         log: progress.Reporter) -> None:  # fmt: skip
    """Compile (nothing is written before the run is known to start), then write, evolve, finish."""
    import numpy as np

    mx, state = _initial(s, start)
    total = np.int32(s.cfg.ga.generations)
    at = int(state.generation)
    to_go = at < s.cfg.ga.generations and not start.stopped
    block = _compile(s, mx, state, total, start, log) if to_go else None
    main = distributed.is_main()
    if main:
        _begin(s, start, held)
    if block is None:
        done = "it had stopped at success" if start.stopped else "every generation is done"
        log(f"resumed at generation {at}: {done}; finishing the run")
        history, run_s = start.history, 0.0
    else:
        state, history, run_s = _evolve(s, start, mx, state, block, log)
    if main:
        _finish(s, start.meta, state, start.metrics, history, run_s, resume, plots, video, log)


@dataclass
class _Setup:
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


def _setup(cfg, seed: int, out: Path, n_devices, checkpoint_every, keep, started: float) -> _Setup:
    from quadstep import config as config_mod
    from quadstep import engines
    from quadstep.evolve import generation as evolve
    from quadstep.model import world as world_mod

    config_mod.validate(cfg)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= C.SEED_MAX:
        raise RunError(f"seed={seed!r}: a seed is an integer from 0 to {C.SEED_MAX} (2**32 - 1)")
    if checkpoint_every is not None and checkpoint_every < 1:
        raise RunError(f"checkpoint_every={checkpoint_every}: must be >= 1 (generations)")
    if keep < 1:
        raise RunError(f"keep_checkpoints={keep}: must be >= 1")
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
    _check_memory(cfg, world, engine)
    evolver = evolve.Evolver(world, cfg, seed, sharding=batch, replicated=replicated, engine=engine)
    every = checkpoint_every or cfg.ga.generations_per_call
    return _Setup(
        cfg, seed, out, world, evolver, batch, replicated, n_dev, every, keep,
        config_mod.to_dict(cfg), rundir.versions(), started,
    )  # fmt: skip


@dataclass
class _Start:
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
    config_changed: bool = False
    metrics: list = field(default_factory=list, repr=False)
    history: list = field(default_factory=list, repr=False)


def _check_memory(cfg, world, engine: str) -> None:
    """RunError if the compiled generation cannot fit in this machine's memory (an estimate:
    every episode's physics state a few times over, and the population's genomes), before
    anything is allocated or written."""
    import jax
    import mujoco

    if engine == "native":  # a state row and the bound outputs per episode, float64
        m = world.model
        full = mujoco.mjtState.mjSTATE_FULLPHYSICS
        per_episode = 8 * (mujoco.mj_stateSize(m, full) + m.nsensordata + 3 * m.nsite + m.nu)
    else:
        from quadstep import _mjx

        data = _mjx.make_data(world.model)
        per_episode = sum(x.nbytes for x in jax.tree.leaves(data) if hasattr(x, "nbytes"))
    episodes = cfg.ga.population * cfg.rollout.n_starts
    need = EPISODE_COPIES * per_episode * episodes + GENOME_COPIES * 4 * cfg.ga.population * cfg.ann.n_genes
    have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if need > 0.8 * have:
        raise RunError(
            f"ga.population={cfg.ga.population} x rollout.n_starts={cfg.rollout.n_starts} = {episodes} "
            f"episodes: the generation needs about {need / 2**30:.1f} GiB of memory, this machine has "
            f"{have / 2**30:.1f} GiB; lower ga.population or rollout.n_starts"
        )


EPISODE_COPIES = 8
"""Copies of an episode's ``mjx.Data`` a compiled generation holds at once (the scan's carry in
and out, the step's temporaries, the unstable-step select): for the memory estimate."""
GENOME_COPIES = 8
"""Copies of the population's genomes (strategy state, asked, parents, children): likewise."""


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _plan(s: _Setup, resume: bool, overwrite: bool, argv: list[str], log: progress.Reporter) -> _Start:
    """What the run starts from, read and checked without writing anything: a fresh run
    directory, or the run to resume in it (a multi-process run: ``_shared_start``)."""
    fresh = s.evolver.init()
    if distributed.process_count() > 1:
        return _shared_start(s, fresh, resume, overwrite, argv, log)
    return _plan_here(s, fresh, resume, overwrite, argv, log)


def _plan_here(s: _Setup, fresh, resume: bool, overwrite: bool, argv: list[str], log) -> _Start:
    import jax

    from quadstep.model import rollout

    if resume:
        return _resume(s, fresh, argv, log)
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
        "started": _now(),
        "episode_steps": rollout.n_steps(s.cfg),
    }
    return _Start(meta, fresh=fresh, overwrite=overwrite)


def _shared_start(s: _Setup, fresh, resume: bool, overwrite: bool, argv: list[str], log) -> _Start:
    """A multi-process run's start: process 0 plans it (reading ``out`` as one process would)
    and the others take its verdict and its state; they never read or write ``out``."""
    from jax.experimental import multihost_utils

    from quadstep.evolve import generation as evolve

    layout = distributed.layout()
    start, error = None, None
    if distributed.is_main():
        try:
            start = _plan_here(s, fresh, resume, overwrite, argv, log)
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
        start = _Start({}, fresh=fresh, resumed=resume, **flags)
    if not start.finished:  # process 0's state to begin from (a checkpoint's, or generation 0's)
        mine = evolve.strongly_typed(start.ckpt.state) if start.ckpt else start.fresh
        start.fresh = multihost_utils.broadcast_one_to_all(mine, is_source=distributed.is_main())
        start.ckpt = start.ckpt if distributed.is_main() else None
    return start


def _begin(s: _Setup, start: _Start, held: contextlib.ExitStack) -> None:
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
        rundir.clear(s.out)
        # run.json (with the seed) before config.json: a directory with a config.json can be resumed
        rundir.write_meta(s.out, start.meta)
        rundir.write_config(s.out, s.cfg_dict)
    rundir.write_metrics(s.out, start.metrics)
    rundir.write_meta(s.out, start.meta)


def _resume(s: _Setup, fresh, argv: list[str], log: progress.Reporter) -> _Start:
    from quadstep import config as config_mod

    saved = rundir.open_run(s.out)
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
        return _Start(meta, ck, resumed=True, finished=True, stopped=stopped)
    if ck is not None and not stopped and until_success.stopped(ck_cfg, ck.metrics):
        log(f"continuing {s.out} past its stop at success (generation {ck.generation})")
    was = rundir.saved_generations(s.out)
    if was != total and not stopped:
        log(f"{'extending' if total > was else 'shortening'} {s.out} from {was} to {total} generations")
        meta.setdefault("extended", []).append({"from": was, "to": total, "time": _now()})
    at = ck.generation if ck else 0
    meta.setdefault("resumes", []).append(
        {"generation": at, "argv": argv, "devices": meta.get("devices"), "time": _now(), "changed": changed}
    )
    meta.pop("finished", None)
    if ck is not None and ck.history is not None:
        history = ck.history  # a missing or damaged best_history.npz is rebuilt from the checkpoint
    else:
        history = rundir.read_history(s.out, before=at) if at else []
    metrics = list(ck.metrics) if ck else []
    return _Start(meta, ck, resumed=True, fresh=fresh, metrics=metrics, history=history, stopped=stopped,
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


def _initial(s: _Setup, start: _Start) -> tuple[Any, Any]:
    """(the mjx.Model or None, the state to start from), placed on the devices."""
    import jax

    from quadstep.evolve import generation as evolve

    put = (lambda x: jax.device_put(x, s.replicated)) if s.replicated is not None else (lambda x: x)
    if distributed.process_count() > 1:  # process 0's state, as every process received it
        return s.evolver.model(), put(jax.device_get(start.fresh))
    state = evolve.strongly_typed(start.ckpt.state) if start.ckpt else start.fresh
    return s.evolver.model(), put(state)


def _evolve(s: _Setup, start: _Start, mx, state, block, log: progress.Reporter) -> tuple[Any, list, float]:
    """Run the compiled block until ga.generations: (final state, best-so-far history, seconds)."""
    import jax
    import numpy as np

    cfg, out = s.cfg, s.out
    main = distributed.is_main()  # the others compute alike and write nothing (process 0 decides)
    total = np.int32(cfg.ga.generations)
    loop = _Loop(s, start.metrics, list(start.history), last_ckpt=int(state.generation), writes=main)
    check = until_success.SuccessCheck(s.world, cfg, s.seed) if cfg.ga.until_success and main else None
    metrics_file = open(out / rundir.METRICS, "a", newline="") if main else contextlib.nullcontext()
    with deferred_signals() as caught, metrics_file as fh:
        writer = rundir.metrics_appender(fh) if main else None
        t_run = time.perf_counter()
        while int(state.generation) < cfg.ga.generations:
            t = time.perf_counter()
            state, m = block(mx, state, total)
            m = jax.device_get(m)
            t_check = time.perf_counter()
            rate = check(state) if check else None
            rate = distributed.share("check", rate)
            loop.check_s += time.perf_counter() - t_check
            loop.record(m, t_check - t, writer, rate)
            if main:
                fh.flush()
            succeeded = cfg.ga.until_success and until_success.reached(cfg, rate)
            signum = max(distributed.gather("signal", caught[0] if caught else 0))
            loop.save(state, force=bool(signum) or succeeded)
            loop.report(log)
            if signum:
                raise Interrupted(out, int(state.generation), cfg.ga.generations, signum)
            if succeeded:
                sets = f"{cfg.ga.champion_starts} validation" + (
                    f" and {cfg.ga.confirm_starts} confirmation" if cfg.ga.confirm_starts else ""
                )
                log(
                    f"stopping at success: a candidate succeeds from at least {rate:.0%} of the "
                    f"{sets} starts after generation {int(state.generation) - 1} "
                    f"({loop.metrics[-1]['elapsed_s']:.0f} s from the start)"
                )
                break
    start.meta["check_s"] = round(start.meta.get("check_s", 0.0) + loop.check_s, 2)  # resumed: both parts
    return state, loop.history, time.perf_counter() - t_run


def _compile(s: _Setup, mx, state, total, start: _Start, log: progress.Reporter):
    """The compiled block of generations (the persistent cache has it after a first run)."""
    from quadstep.model import rollout

    cfg = s.cfg
    t0 = time.perf_counter()
    log(f"compiling {cfg.ga.generations_per_call} generations as one call (cached for these shapes)...")
    block = s.evolver.block.lower(mx, state, total).compile()
    start.meta["compile_s"] = round(time.perf_counter() - t0, 2)
    at = int(state.generation)
    resumed = (
        f"resumed at generation {at} ({start.ckpt.path.name if start.ckpt else 'no checkpoint yet'}); "
        if start.resumed
        else ""
    )
    log(
        f"quadstep {__version__}: seed {s.seed}, population {cfg.ga.population} x {cfg.rollout.n_starts} "
        f"starts, {cfg.ga.generations} generations of {rollout.n_steps(cfg)} steps on {s.n_dev} "
        f"device(s); {resumed}compiled in {start.meta['compile_s']:.1f} s -> {s.out}"
    )
    return block


class _Loop:
    """The host side of the generation loop: metrics rows, the best-so-far history,
    checkpoints and progress, after each compiled block."""

    def __init__(self, s: _Setup, metrics: list[dict], history: rundir.History, last_ckpt: int,
                 writes: bool = True):  # fmt: skip
        from quadstep.model import rollout

        self.s, self.metrics, self.history, self.last_ckpt = s, metrics, history, last_ckpt
        self.writes = writes  # False on a multi-process run's processes other than 0
        # elapsed_s goes on from the last row a resumed run recorded (a killed part's rest is lost)
        before = metrics[-1].get("elapsed_s", 0.0) if metrics else 0.0
        self.elapsed_before = before if isinstance(before, int | float) else 0.0
        self.steps_per_gen = rollout.env_steps_per_generation(s.cfg)
        self.gen_walls: list[float] = []
        self.check_s = 0.0  # seconds in the until_success checks (not in wall_s)
        self.n = 0

    def record(self, m, wall: float, writer, validation: float | None = None) -> None:
        """Append the block's rows (metrics.csv, the history of best-so-far genomes);
        validation: the block's validation success rate (its last row), if checked."""
        import numpy as np

        cfg = self.s.cfg
        self.n = n = min(cfg.ga.generations_per_call, cfg.ga.generations - int(m.generation[0]))
        per_gen = wall / n
        self.gen_walls.append(per_gen)
        elapsed = self.elapsed_before + time.time() - self.s.started
        for j in range(n):
            row = m.row(j)
            last = j == n - 1
            row.update(
                validation_success=round(validation, 4) if validation is not None and last else np.nan,
                wall_s=round(per_gen, 4),
                env_steps_per_s=round(self.steps_per_gen / per_gen),
                elapsed_s=round(elapsed - (n - 1 - j) * per_gen, 2),
            )
            if self.writes:
                writer.writerow(row)
            if row["best"] > (self.metrics[-1]["best_ever"] if self.metrics else -np.inf):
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
        import numpy as np

        total, last = self.s.cfg.ga.generations, self.metrics[-1]
        left = (total - last["generation"] - 1) * float(np.median(self.gen_walls))
        log.generations(self.metrics[-self.n :], total, self.steps_per_gen / self.gen_walls[-1], left)


def _finish(s: _Setup, meta: dict, state, metrics: list[dict], history: rundir.History, run_s: float,
            resume: bool, plots: bool, video: bool, log: progress.Reporter, an=None) -> None:  # fmt: skip
    """Choose the champion, judge it on held-out starts, write best.npz, summary.json, run.json.
    an: the MJX recording engine to judge with (default: one built here; a sweep shares one)."""
    import numpy as np

    from quadstep import engines
    from quadstep.runs import judge

    cfg, out = s.cfg, s.out
    meta.setdefault("compile_s", 0.0)
    meta.setdefault("check_s", 0.0)
    an = engines.make(s.world, cfg, name="mjx", record=True) if an is None else an
    log(
        f"choosing the champion: the best-so-far genomes and the last generation's best "
        f"{cfg.ga.champion_candidates}, from {cfg.ga.champion_starts} validation starts"
    )
    rundir.write_history(out, history)  # again: a resumed run may have rebuilt it from its checkpoint
    champion = judge.choose_champion(an, cfg, s.seed, state, history)
    best = champion.pop("best")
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
    summary = judge.final_evaluation(
        an, s.seed, best, out, metrics if plots else None, video, engine=s.evolver.engine
    )
    summary["champion"] = champion
    summary["until_success"] = _success_figures(cfg, metrics)
    if "error" in summary.get("video", {}):
        log(f"warning: {summary['video']['error']}")
    summary["run"] = {
        k: meta[k] for k in ("compile_s", "run_s", "check_s", "median_env_steps_per_s", "generations_run")
    }
    rundir.write_summary(out, summary)
    meta["finished"] = _now()
    rundir.write_meta(out, meta)  # last: a run.json with "finished" marks a complete run
    h = summary["heldout"]
    log(
        f"done in {progress.fmt_time(run_s)}: best E {best.fitness:.1f} (generation {best.generation}; "
        f"re-run alone {summary['reevaluation']['fitness']:.1f}), held-out success "
        f"{h['successes']}/{h['starts']}, final distance {h['median_final_distance']:.2f} m "
        f"(started {s.world.start_distance:.2f} m); wrote {out}"
    )


def _success_figures(cfg, metrics: list[dict]) -> dict[str, Any]:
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
