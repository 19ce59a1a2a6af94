"""The host loop of one run around its compiled block of generations (``run``).

``run`` compiles the block (nothing is written before the run is known to start), begins
the run, evolves it block by block (``_evolve``: the stop at success and a signal's clean
stop after each block, ``lifecycle.Progress.after_block``) and finishes it.
``quadstep.runs.training.train`` calls it once the run's processes have joined.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import jax
import numpy as np

from quadstep import __version__, distributed
from quadstep.errors import Interrupted
from quadstep.model import rollout
from quadstep.runs import lifecycle, memory, progress, rundir, until_success
from quadstep.runs.lifecycle import Setup, Start


def run(s: Setup, start: Start, held: contextlib.ExitStack, resume: bool, plots: bool, video: bool,
         log: progress.Reporter) -> None:  # fmt: skip
    """Compile (nothing is written before the run is known to start), then write, evolve, finish."""
    mx, state = lifecycle.initial(s, start)
    total = np.int32(s.cfg.ga.generations)
    at = int(state.generation)
    to_go = at < s.cfg.ga.generations and not start.stopped
    block = _compile(s, mx, state, total, start, log) if to_go else None
    main = distributed.is_main()
    with lifecycle.replacing([s.out] if main else []):
        if main:
            lifecycle.begin(s, start, held)
        if block is None:
            done = "it had stopped at success" if start.stopped else "every generation is done"
            log(f"resumed at generation {at}: {done}; finishing the run")
            history, run_s = start.history, 0.0
        else:
            state, history, run_s = _evolve(s, start, mx, state, block, log)
    if main:
        lifecycle.finish(s, start.meta, state, start.metrics, history, run_s, resume, plots, video, log)


def _compile(s: Setup, mx: Any, state: Any, total: Any, start: Start, log: progress.Reporter) -> Any:
    """The compiled block of generations (the persistent cache has it after a first run)."""
    cfg = s.cfg
    t0 = time.perf_counter()
    if cfg.ga.generations_per_call > cfg.ga.block:
        log(
            f"ga.generations_per_call={cfg.ga.generations_per_call} is longer than the run: blocks of {cfg.ga.block}"
        )
    log(f"compiling {cfg.ga.block} generations as one call (cached for these shapes)...")
    block = s.evolver.block.lower(mx, state, total).compile()
    memory.check_compiled(block, "the block of generations")  # before anything is written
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


def _evolve(
    s: Setup, start: Start, mx: Any, state: Any, block: Any, log: progress.Reporter
) -> tuple[Any, list, float]:
    """Run the compiled block until ga.generations, or the stop at success, or a signal:
    (final state, best-so-far history, seconds)."""
    cfg, out = s.cfg, s.out
    main = distributed.is_main()  # the others compute alike and write nothing (process 0 decides)
    total = np.int32(cfg.ga.generations)
    prog = lifecycle.Progress(
        s, start.metrics, list(start.history), last_ckpt=int(state.generation), writes=main
    )
    check = until_success.SuccessCheck(s.world, cfg, s.seed) if cfg.ga.until_success and main else None
    metrics_file = open(out / rundir.METRICS, "a", newline="") if main else contextlib.nullcontext()
    with lifecycle.deferred_signals() as caught, metrics_file as fh:
        writer = rundir.metrics_appender(fh) if main else None
        t_run = time.perf_counter()
        while int(state.generation) < cfg.ga.generations:
            t = time.perf_counter()
            state, m = block(mx, state, total)
            m = jax.device_get(m)
            wall = time.perf_counter() - t
            signalled = lambda: max(distributed.gather("signal", caught[0] if caught else 0))  # noqa: E731
            succeeded, signum = prog.after_block(state, m, wall, check, fh, writer, signalled, log)
            if signum:
                raise Interrupted(out, int(state.generation), cfg.ga.generations, signum)
            if succeeded:
                break
    start.meta["check_s"] = round(start.meta.get("check_s", 0.0) + prog.check_s, 2)  # resumed: both parts
    return state, prog.history, time.perf_counter() - t_run
