"""A sweep: R training runs of one shape evolved together as one compiled program.

``sweep(cfgs, seeds, outs)`` makes the R run directories that R calls of
``training.train(cfg_r, seed_r, out_r)`` would make, each with its own keys, strategy
state, metrics.csv, history, checkpoints, champion and summary, but with one compiled
block for all of them (``quadstep.evolve.sweep``): one call runs every run's next
generations, and the host then does, run by run, what ``train``'s loop does after a
block (``lifecycle.Progress.after_block``: its rows, its until_success check, its
checkpoint).  It is made of the steps ``train`` takes (``quadstep.runs.lifecycle``), so a
run of a sweep is a run: ``quadstep.load(out)`` reads it, ``train(resume=True)``
continues it alone, ``sweep(resume=True)`` continues them all.

What differs from R runs made one by one: the wall-clock columns (the block's seconds
are every run's: wall_s is the sweep's seconds per generation, env_steps_per_s a run's
steps over them) and run.json's timings and its "sweep" record.  A run that stopped at
success is frozen (its state no longer changes) while the others go on.  The native engine
skips its episodes; MJX computes them, being part of the one batch, until at most
``compact`` (a half by default) of the batch's runs still evolve: the batch is then
re-formed of those alone (one more compile, of fewer runs; natively each run still
computes, bit for bit, what it computes alone).  On a GPU that a sweep does not saturate,
``compact=0`` keeps the one compiled program.
"""

from __future__ import annotations

import contextlib
import copy
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from quadstep import config as config_mod
from quadstep import engines
from quadstep.errors import ConfigError, Interrupted, RunError
from quadstep.evolve import strategies
from quadstep.evolve import sweep as core_sweep
from quadstep.runs import checkpoint, lifecycle, memory, progress, rundir, until_success
from quadstep.runs.run import load

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.runs.run import Run


class SweepInterrupted(Interrupted):
    """SIGINT or SIGTERM stopped a sweep between blocks, after every run still evolving
    wrote a checkpoint.  outs: the run directories; ``sweep(..., resume=True)`` goes on."""

    def __init__(self, outs: list[Path], generation: int, total: int, signum: int):
        super().__init__(outs[0], generation, total, signum)
        self.outs = outs
        self.args = (
            f"interrupted at generation {generation}/{total}, checkpoints written; continue the "
            f"{len(outs)} runs with resume=True (the same cfgs, seeds and outs)",
        )


def sweep(
    cfgs: Config | Sequence[Config],
    seeds: Sequence[int],
    outs: str | Path | Sequence[str | Path],
    *,
    resume: bool = False,
    overwrite: bool = False,
    checkpoint_every: int | None = None,
    keep_checkpoints: int = checkpoint.KEEP,
    plots: bool = True,
    video: bool = True,
    n_devices: int | None = None,
    log: progress.Reporter | Callable[[str], Any] | str | None = "auto",
    argv: list[str] | None = None,
    started: float | None = None,
    compact: float = 0.5,
) -> list[Run]:
    """Train R runs as one compiled program; return them (``quadstep.load`` of each out).

    Args:
      cfgs: one config for every run, or R configs that differ only in
        ``quadstep.evolve.sweep.VMAPPED`` values (and those only with a ga.strategy of ``evolve.GAS``).
      seeds: R seeds.
      outs: R run directories, or one directory that gets ``seed<S>`` (``run<i>-seed<S>``
        where seeds repeat) inside it.
      resume, overwrite, checkpoint_every, keep_checkpoints, plots, video, n_devices, log,
        argv, started: as ``training.train``, for every run (resume: each from its newest
        checkpoint; runs at different generations go on together, finished ones are left).
      compact: once at most this fraction of the batch's runs is still evolving, the batch is
        re-formed (and compiled again) of those alone; 0: never, 1: whenever a run stops.

    Raises:
      ConfigError, RunError, CheckpointError for bad input, before any run directory is
      written; ``SweepInterrupted`` on SIGINT or SIGTERM (checkpoints written).
    """
    started = time.time() if started is None else started
    own_reporter = isinstance(log, str)
    reporter = progress.Reporter(log) if isinstance(log, str) else progress.as_reporter(log)
    try:
        if not 0 <= compact <= 1:  # NaN too
            raise RunError(f"compact={compact}: give a fraction of the runs, 0 (never) to 1")
        cfgs, seeds, outs = _runs(cfgs, seeds, outs)
        argv = sys.argv if argv is None else argv
        with contextlib.ExitStack() as held:
            for o in outs:  # before the compile: a second writer waits for nothing
                if Path(o).is_dir():
                    held.enter_context(rundir.lock(o))
            setups = [
                lifecycle.setup(c, s, o, n_devices, checkpoint_every, keep_checkpoints, started)
                for c, s, o in zip(cfgs, seeds, outs, strict=True)
            ]
            _check_memory(setups)
            logs = [_run_log(reporter, s) for s in setups]
            starts = [
                lifecycle.plan(s, resume, overwrite, argv, lg) for s, lg in zip(setups, logs, strict=True)
            ]
            todo = [i for i, st in enumerate(starts) if not st.finished]
            if todo:
                _run(
                    [setups[i] for i in todo], [starts[i] for i in todo], [logs[i] for i in todo],
                    held, resume, plots, video, reporter, compact,
                )  # fmt: skip
    finally:
        if own_reporter:
            reporter.close()
    return [load(o) for o in outs]


def _runs(cfgs, seeds, outs) -> tuple[list, list[int], list[Path]]:
    """The R (config, seed, out) of a sweep, checked: ConfigError or RunError, nothing written."""
    seeds = list(seeds)
    if not seeds:
        raise RunError("seeds=[]: a sweep needs at least one run")
    cfgs = [cfgs] * len(seeds) if isinstance(cfgs, config_mod.Config) else list(cfgs)
    if len(cfgs) != len(seeds):
        raise RunError(f"{len(cfgs)} configs for {len(seeds)} seeds: give one config, or one per seed")
    if isinstance(outs, str | Path):
        repeat = len(set(seeds)) < len(seeds)
        outs = [Path(outs) / (f"run{i}-seed{s}" if repeat else f"seed{s}") for i, s in enumerate(seeds)]
    outs = [Path(o) for o in outs]
    if len(outs) != len(seeds):
        raise RunError(f"{len(outs)} outs for {len(seeds)} runs: give one run directory per run")
    if len({o.resolve() for o in outs}) < len(outs):
        raise RunError(f"outs={[str(o) for o in outs]}: two runs would share a run directory")
    if cfgs[0].curriculum.key:
        raise ConfigError(
            f"curriculum.key={cfgs[0].curriculum.key!r}: a sweep's runs share one compiled world, so "
            "a curriculum (which changes the world stage by stage) runs with python -m quadstep.train, "
            "one run per seed; leave curriculum.key empty in a sweep"
        )
    first = config_mod.to_dict(cfgs[0])
    for i, c in enumerate(cfgs[1:], 1):
        config_mod.validate(c)
        d = config_mod.diff(first, config_mod.to_dict(c), ignore=core_sweep.VMAPPED)
        if d:
            raise ConfigError(
                f"the sweep's run {i} differs from run 0 in {'; '.join(d[:5])} (run 0 != run {i}): "
                f"a sweep is one compiled program, so its runs may differ only in their seeds and "
                f"{', '.join(core_sweep.VMAPPED)}; make them separate sweeps"
            )
        varied = config_mod.diff(first, config_mod.to_dict(c))
        if varied and cfgs[0].ga.strategy not in strategies.GAS:
            raise ConfigError(
                f"the sweep's run {i} differs from run 0 in {'; '.join(varied)}: with ga.strategy="
                f"{cfgs[0].ga.strategy!r} these are baked into the strategy, so only the seeds may "
                f"differ (or use {' or '.join(strategies.GAS)})"
            )
    return cfgs, seeds, outs


def _check_memory(setups: list) -> None:
    """RunError if the sweep's batch would not fit (``memory.check_memory``): MJX runs the
    R x P x K episodes as one batch; the native engine runs each run's P x K in turn, which
    each run's own setup has checked."""
    s, r = setups[0], len(setups)
    if r == 1 or s.evolver.engine == "native":
        return
    try:
        memory.check_memory(config_mod.replace(s.cfg, {"ga.population": r * s.cfg.ga.population}),
                               s.world, s.evolver.engine)  # fmt: skip
    except RunError as e:
        raise RunError(
            f"a sweep of {r} runs is one batch of {r} x the population: {e}; sweep fewer runs"
        ) from None


def _run_log(reporter: progress.Reporter, s) -> progress.Reporter:
    """A lines reporter that prefixes each line with the run's directory name."""
    tag = s.out.name
    mode = "quiet" if reporter.mode == "quiet" else "lines"
    return progress.Reporter(mode, emit=lambda line: reporter(f"[{tag}] {line}"))


def _run(setups, starts, logs, held, resume, plots, video, reporter, compact) -> None:
    """Compile the runs' block, write each run's first files, evolve them together, finish each."""
    cfg = setups[0].cfg
    states = [lifecycle.initial(s, st) for s, st in zip(setups, starts, strict=True)]
    mx = setups[0].evolver.model()
    live = [int(st.generation) < cfg.ga.generations and not start.stopped
            for st, start in zip(states, starts, strict=True)]  # fmt: skip
    batch = None
    if any(live):
        reporter(f"compiling {cfg.ga.block} generations of {len(setups)} runs as one call...")
        runs = list(range(len(setups)))
        if 0 < compact and sum(live) <= compact * len(runs):  # a resumed sweep: the live runs alone
            runs = [r for r in runs if live[r]]
        batch = _Batch(setups, runs, states, [live[r] for r in runs], mx)
        reporter(
            f"sweep of {len(setups)} runs: population {cfg.ga.population} x {cfg.rollout.n_starts} starts "
            f"each, compiled in {batch.compile_s:.1f} s -> {', '.join(str(s.out) for s in setups)}"
        )
    histories = [st.history for st in starts]
    run_s = 0.0
    with lifecycle.replacing([s.out for s in setups]):
        for i, (s, start) in enumerate(zip(setups, starts, strict=True)):
            if batch is not None:
                start.meta["compile_s"] = batch.compile_s
            start.meta["sweep"] = {"runs": len(setups), "index": i, "outs": [str(x.out) for x in setups]}
            lifecycle.begin(s, start, held)
        if batch is not None:
            states, histories, run_s = _evolve(setups, starts, logs, batch, states, compact, reporter)
    shared = None
    for i, (s, start, lg) in enumerate(zip(setups, starts, logs, strict=True)):
        if batch is None:
            lg("resumed: every generation is done or it had stopped at success; finishing the run")
        shared = shared or _analyser(s)
        an = copy.copy(shared)
        an.cfg = s.cfg  # the same episodes (the configs differ only in ga values), the run's own config
        lifecycle.finish(s, start.meta, states[i], start.metrics, histories[i], run_s,
                         resume, plots, video, lg, an=an)  # fmt: skip


def _analyser(s: lifecycle.Setup) -> engines.Engine:
    return engines.make(s.world, s.cfg, name="mjx", record=True)


class _Batch:
    """The compiled block of some of the sweep's runs (``runs``: their indices), with their
    stacked state on the devices; ``live`` (one per batch run) is False for a frozen run."""

    def __init__(self, setups, runs: list[int], states: list, live: list[bool], mx):
        t0 = time.perf_counter()
        self.runs, self.mx = runs, mx
        self.ev = core_sweep.SweepEvolver([setups[r].evolver for r in runs])
        self.state = core_sweep.stack([states[r] for r in runs])
        if self.ev.replicated is not None:
            self.state = jax.device_put(self.state, self.ev.replicated)
        self.live = np.array(live)
        self.total = np.int32(setups[0].cfg.ga.generations)
        self.block = self.ev.block.lower(
            mx, self.state, self.ev.keys, self.ev.params, self.live, self.total
        ).compile()
        memory.check_compiled(self.block, f"the block of {len(runs)} runs")
        self.compile_s = round(time.perf_counter() - t0, 2)

    def step(self) -> Any:
        """The block's generations for every live run: their metrics (T, R, ...) on the host."""
        self.state, m = self.block(self.mx, self.state, self.ev.keys, self.ev.params, self.live, self.total)
        return jax.device_get(m)

    def unstack(self, b: int) -> Any:
        return core_sweep.unstack(self.state, b)


def _evolve(
    setups, starts, logs, batch: _Batch, states: list, compact: float, reporter
) -> tuple[list, list, float]:
    """The host loop: the block for the batch's runs, then each live run's step after it
    (``lifecycle.Progress.after_block``); the batch re-formed of the live runs once they are
    at most ``compact`` of it.  Returns (each run's final state, each run's best-so-far
    history, seconds)."""
    cfg = setups[0].cfg
    total = cfg.ga.generations
    runs = [lifecycle.Progress(s, st.metrics, list(st.history), last_ckpt=int(x.generation))
            for s, st, x in zip(setups, starts, states, strict=True)]  # fmt: skip
    checks = [until_success.SuccessCheck(s.world, s.cfg, s.seed) if s.cfg.ga.until_success else None
              for s in setups]  # fmt: skip
    states = list(states)
    with lifecycle.deferred_signals() as caught, contextlib.ExitStack() as files:
        fhs = [files.enter_context(open(s.out / rundir.METRICS, "a", newline="")) for s in setups]
        writers = [rundir.metrics_appender(fh) for fh in fhs]
        signalled = lambda: caught[0] if caught else 0  # noqa: E731
        t_run = time.perf_counter()
        while batch.live.any():
            t = time.perf_counter()
            m = batch.step()
            wall = time.perf_counter() - t
            for b in [int(i) for i in batch.live.nonzero()[0]]:
                r = batch.runs[b]
                states[r] = batch.unstack(b)
                row = jax.tree.map(lambda x: x[:, b], m)  # noqa: B023
                succeeded, _ = runs[r].after_block(states[r], row, wall, checks[r], fhs[r], writers[r],
                                                   signalled, logs[r], key=f"check-{r}")  # fmt: skip
                batch.live[b] = not succeeded and int(states[r].generation) < setups[r].cfg.ga.generations
            if caught:  # every run that evolved in the block checkpoints (a signal may land mid-loop)
                for r, run in enumerate(runs):
                    if run.last_ckpt < int(states[r].generation):
                        run.save(states[r], force=True)
                gen = max(int(x.generation) for x in states)
                raise SweepInterrupted([s.out for s in setups], gen, total, caught[0])
            n_live = int(batch.live.sum())
            if 0 < n_live < len(batch.runs) and n_live <= compact * len(batch.runs):
                live = [batch.runs[b] for b in batch.live.nonzero()[0]]
                batch = _Batch(setups, live, states, [True] * n_live, batch.mx)
                for r in live:
                    starts[r].meta["compile_s"] = round(
                        starts[r].meta.get("compile_s", 0.0) + batch.compile_s, 2
                    )
                reporter(
                    f"{n_live} runs still evolving: the batch re-formed of them, compiled in {batch.compile_s:.1f} s"
                )
    for st, run in zip(starts, runs, strict=True):
        st.meta["check_s"] = round(st.meta.get("check_s", 0.0) + run.check_s, 2)
    return states, [run.history for run in runs], time.perf_counter() - t_run
