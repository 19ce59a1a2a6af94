"""The host loop of one run around its compiled block of generations (``run``).

``run`` compiles the block (nothing is written before the run is known to start), begins
the run, evolves it block by block (``_evolve``: the stop at success and a signal's clean
stop after each block, ``lifecycle.Progress.after_block``) and finishes it.
``quadstep.runs.training.train`` calls it once the run's processes have joined.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from quadstep import __version__, distributed
from quadstep.errors import Interrupted
from quadstep.evolve import curriculum
from quadstep.evolve import generation as evolve
from quadstep.model import rollout
from quadstep.model import world as world_mod
from quadstep.runs import lifecycle, memory, progress, rundir, until_success
from quadstep.runs.lifecycle import Setup, Start


@dataclass
class Stage:
    """What one curriculum stage (``quadstep.evolve.curriculum``; the whole run without one)
    evolves with: its config and world, their Evolver, the mjx.Model (None natively), the
    compiled block and the stop at success's check (None where the run has none)."""

    index: int
    cfg: Any
    world: Any
    evolver: Any
    mx: Any
    block: Any
    check: until_success.SuccessCheck | None


def run(s: Setup, start: Start, held: contextlib.ExitStack, resume: bool, plots: bool, video: bool,
         log: progress.Reporter) -> None:  # fmt: skip
    """Compile (nothing is written before the run is known to start), then write, evolve, finish."""
    state = lifecycle.initial(s, start)
    at = int(state.generation)
    to_go = at < s.cfg.ga.generations and not start.stopped
    index = until_success.stage_at(s.cfg, start.metrics)
    if to_go and start.metrics and index != until_success.row_stage(start.metrics[-1]):
        state = curriculum.restart(state)  # resumed where a stage had just passed
    stage = _stage(s, index, state, start, log) if to_go else None
    main = distributed.is_main()
    with lifecycle.replacing([s.out] if main else []):
        if main:
            lifecycle.begin(s, start, held)
        if stage is None:
            done = "it had stopped at success" if start.stopped else "every generation is done"
            log(f"resumed at generation {at}: {done}; finishing the run")
            history, run_s = start.history, 0.0
        else:
            state, history, run_s = _evolve(s, start, stage, state, log)
    if main:
        lifecycle.finish(s, start.meta, state, start.metrics, history, run_s, resume, plots, video, log)


def _stage(s: Setup, index: int, state: Any, start: Start, log: progress.Reporter) -> Stage:
    """Stage ``index``'s pieces, its block compiled (the persistent cache has it after a
    first run); the last stage (the whole run without a curriculum) is the run's own."""
    cfg, world, evolver = s.cfg, s.world, s.evolver
    if index < curriculum.n_stages(s.cfg) - 1:
        cfg = curriculum.stage_config(s.cfg, index)
        world = world_mod.load(cfg.world)
        evolver = evolve.Evolver(world, cfg, s.seed, s.batch, s.replicated, engine=s.evolver.engine)
    if curriculum.enabled(s.cfg):
        key = s.cfg.curriculum.key
        log(
            f"curriculum stage {index} of {curriculum.n_stages(s.cfg)}: {key}={curriculum.values(s.cfg)[index]}"
        )
    mx = evolver.model()
    block = _compile(s, evolver, mx, state, start, log)
    check = (
        until_success.SuccessCheck(world, cfg, s.seed)
        if cfg.ga.until_success and distributed.is_main()
        else None
    )
    return Stage(index, cfg, world, evolver, mx, block, check)


def _compile(s: Setup, evolver: Any, mx: Any, state: Any, start: Start, log: progress.Reporter) -> Any:
    """The compiled block of generations (the persistent cache has it after a first run)."""
    cfg = s.cfg
    t0 = time.perf_counter()
    if cfg.ga.generations_per_call > cfg.ga.block:
        log(
            f"ga.generations_per_call={cfg.ga.generations_per_call} is longer than the run: blocks of {cfg.ga.block}"
        )
    log(f"compiling {cfg.ga.block} generations as one call (cached for these shapes)...")
    block = evolver.block.lower(mx, state, np.int32(cfg.ga.generations)).compile()
    memory.check_compiled(block, "the block of generations")  # before anything is written
    compile_s = time.perf_counter() - t0
    start.meta["compile_s"] = round(start.meta.get("compile_s", 0.0) + compile_s, 2)  # every stage's
    at = int(state.generation)
    resumed = (
        f"resumed at generation {at} ({start.ckpt.path.name if start.ckpt else 'no checkpoint yet'}); "
        if start.resumed
        else ""
    )
    log(
        f"quadstep {__version__}: seed {s.seed}, population {cfg.ga.population} x {cfg.rollout.n_starts} "
        f"starts, {cfg.ga.generations} generations of {rollout.n_steps(cfg)} steps on {s.n_dev} "
        f"device(s); {resumed}compiled in {compile_s:.1f} s -> {s.out}"
    )
    return block


def _evolve(
    s: Setup, start: Start, stage: Stage, state: Any, log: progress.Reporter
) -> tuple[Any, list, float]:
    """Run the compiled blocks until ga.generations, or the stop at success (at the last
    stage of a curriculum), or a signal: (final state, best-so-far history, seconds).
    A stage whose check passed is followed by the next, from the same population."""
    cfg, out = s.cfg, s.out
    main = distributed.is_main()  # the others compute alike and write nothing (process 0 decides)
    total = np.int32(cfg.ga.generations)
    prog = lifecycle.Progress(
        s, start.metrics, list(start.history), last_ckpt=int(state.generation), writes=main
    )
    metrics_file = open(out / rundir.METRICS, "a", newline="") if main else contextlib.nullcontext()
    with lifecycle.deferred_signals() as caught, metrics_file as fh:
        writer = rundir.metrics_appender(fh) if main else None
        t_run = time.perf_counter()
        while int(state.generation) < cfg.ga.generations:
            t = time.perf_counter()
            state, m = stage.block(stage.mx, state, total)
            m = jax.device_get(m)
            wall = time.perf_counter() - t
            signalled = lambda: max(distributed.gather("signal", caught[0] if caught else 0))  # noqa: E731
            succeeded, signum = prog.after_block(state, m, wall, stage.check, fh, writer, signalled, log)
            if signum:
                raise Interrupted(out, int(state.generation), cfg.ga.generations, signum)
            if succeeded:
                break
            index = until_success.stage_at(cfg, prog.metrics)
            if index != stage.index and int(state.generation) < cfg.ga.generations:
                state = curriculum.restart(state)
                stage = _stage(s, index, state, start, log)  # its compile counted in compile_s
                prog.stage = index
    start.meta["check_s"] = round(start.meta.get("check_s", 0.0) + prog.check_s, 2)  # resumed: both parts
    return state, prog.history, time.perf_counter() - t_run
