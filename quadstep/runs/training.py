"""One evolution run: ``train``, the steps of ``quadstep.runs.lifecycle`` around one compiled block.

``train`` joins the run's processes, sets the run up and plans it; ``quadstep.runs.evolving``
compiles its block of generations, begins the run, evolves it block by block and finishes it.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from quadstep import distributed
from quadstep.errors import Interrupted, RunError
from quadstep.runs import checkpoint, evolving, lifecycle, progress, rundir
from quadstep.runs.run import Run, load

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.runs.lifecycle import Setup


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
    init: str | Path | Run | None = None,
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
      init: warm-start a new run from another run (its directory, or a ``Run``): generation 0
        is its last population, or its champion (``quadstep.runs.warm``); the network
        (``ann``) must be this run's, the world and the rest of the config may differ.

    Returns:
      The finished ``Run`` (``quadstep.load(out)``); on a process other than 0, once process 0
      has finished, the same where it can read ``out``, else None.

    Raises:
      ConfigError, WorldError, RunError, CheckpointError (all ``QuadstepError``) for bad
      input, before anything in ``out`` is written; ``Interrupted`` on a signal.
    """
    started = time.time() if started is None else started
    distributed.initialize(cluster)

    main = distributed.is_main()
    if not main:  # process 0 logs for the run
        log = "quiet"
    own_reporter = isinstance(log, str)
    reporter = progress.Reporter(log) if isinstance(log, str) else progress.as_reporter(log)
    try:
        for name, flag in (("overwrite", overwrite), ("resume", resume), ("plots", plots), ("video", video)):
            if not isinstance(flag, bool):
                raise RunError(f"{name}={flag!r}: give True or False")
        out = _out(out, seed)
        distributed.note_run_dir(out)
        with contextlib.ExitStack() as held:
            if main and out.is_dir():  # held for the run's life (a new directory: once made), from
                held.enter_context(rundir.lock(out))  # before the compile: a second writer waits for nothing
            setup = lifecycle.setup(cfg, seed, out, n_devices, checkpoint_every, keep_checkpoints, started)
            try:
                distributed.agree(_agreement(setup, resume, overwrite))
            except RunError:
                distributed.finished()  # every process refuses alike: none is lost to the others
                raise
            start = lifecycle.plan(
                setup, resume, overwrite, sys.argv if argv is None else argv, reporter, init
            )
            if not start.finished:
                evolving.run(setup, start, held, resume, plots, video, reporter)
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


def _out(out: Any, seed: Any) -> Path:
    """The run directory: ``out``, or runs/seed<SEED>-<time>; RunError if out is no path."""
    if out is None:
        return Path(f"runs/seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    if isinstance(out, bytes) or not isinstance(out, str | os.PathLike):
        raise RunError(f"out={out!r}: give the run directory as a path (a str or pathlib.Path)")
    return Path(out)


def _agreement(s: Setup, resume: bool, overwrite: bool) -> dict[str, Any]:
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
