"""``python -m quadstep.evaluate RUN_DIR``: watch a trained gait, and read one episode closely.

Loads a run directory (its config, seed and champion, or any genome with
``--genome FILE``), runs one episode of the genome from one of the seed's held-out
starts (``--start N``; ``--starts training`` for the best generation's own), on MJX
(as training did) or on native MuJoCo (``--engine native``, float64 C physics: does
the gait survive a change of simulator?), prints how it went (success, final
distance, when it crossed the step and reached the goal), and writes into
``RUN_DIR/eval-<engine>-<starts><N>/`` (or ``--out``) the files of
``quadstep.runs.rundir.EPISODE_FILES``: episode.json (the printed figures),
episode.mp4 (``--gif`` adds episode.gif; ``--no-video`` skips it) and the plots.

The same from Python: ``quadstep.load(RUN_DIR).episode(...)`` (``quadstep.runs.episode``).
Bad input (no run there, a genome of the wrong size, a start out of range) is one
line on stderr, exit code 2, and writes nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from quadstep import atomic, devices
from quadstep.cli import common as _cli
from quadstep.constants import ENGINES, EPISODE_STARTS
from quadstep.errors import QuadstepError, RunError, VideoError

FLAGS = {"genome": "--genome", "start": "--start", "starts": "--starts", "engine": "--engine",
         "seconds": "--seconds", "out": "--out", "cache_dir": "--cache-dir"}  # fmt: skip
"""The episode's arguments as this command's flags (for its error messages)."""


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(
        "python -m quadstep.evaluate",
        "Run a trained gait for one episode: print how it went, write plots and a video.",
        epilog="Example: python -m quadstep.evaluate runs/seed0-20261214-120000 --gif --engine native",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by python -m quadstep.train")
    p.add_argument(
        "--genome", default=None, help="genome file (.npz with 'genome', or .npy) (default: RUN_DIR/best.npz)"
    )
    p.add_argument("--start", type=int, default=0, help="which start (index into --starts)")
    p.add_argument(
        "--starts",
        choices=EPISODE_STARTS,
        default="heldout",
        help="the seed's held-out starts (never used in training), or the best generation's own",
    )
    p.add_argument("--engine", choices=ENGINES, default="mjx", help="MJX (as in training) or native MuJoCo")
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="episode length in s (default: the run's rollout.episode_seconds)",
    )
    p.add_argument(
        "--out", default=None, help="output directory (default: RUN_DIR/eval-<engine>-<starts><N>)"
    )
    p.add_argument("--no-video", action="store_true", help="skip episode.mp4")
    p.add_argument("--gif", action="store_true", help="also write episode.gif (smaller, for READMEs)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    _cli.add_set_option(p, example="video.width=1280 --set video.height=720")
    _cli.add_cache_option(p)
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return p


def main(argv: list[str] | None = None) -> int:
    return _cli.run_main(_main, argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep.runs import rundir  # here: jax loads after the devices are set
    from quadstep.runs.run import load

    say = (lambda *_: None) if args.quiet else (lambda s: print(s, flush=True))
    try:
        run = load(args.run_dir, args.overrides)
        run.genome_of(args.genome)  # a bad --genome fails before any work
        out = Path(args.out) if args.out else None
        if out is not None and out.exists() and not out.is_dir():
            raise RunError(f"out={out} exists and is not a directory")
        rundir.check_writable(out or run.dir)  # before the episode runs, not after
        _cli.enable_cache(args)
        best = "" if run.best is None or args.genome else (
            f", best of generation {run.best.generation} (E {run.best.fitness:.1f})"
        )  # fmt: skip
        say(f"run {run.dir}: seed {run.seed}{best}; running one episode on {args.engine}...")
        ep = run.episode(
            args.start, starts=args.starts, engine=args.engine, seconds=args.seconds, genome=args.genome
        )
    except QuadstepError as e:
        return _cli.error(e, FLAGS)
    out = out or ep.default_dir()
    fig = ep.figures()
    say(ep.report())
    out.mkdir(parents=True, exist_ok=True)
    atomic.atomic_write_json(out / "episode.json", fig)
    if not args.no_plots:
        ep.plots(out)
    for suffix, wanted in ((".mp4", not args.no_video), (".gif", args.gif)):
        if not wanted:
            continue
        t0 = time.perf_counter()
        try:
            path = ep.video(out / f"episode{suffix}")
        except VideoError as e:
            print(f"warning: {e}", file=sys.stderr)
            continue
        say(f"rendered {path.name} in {time.perf_counter() - t0:.1f} s")
    say(rundir.describe(out))
    return 0


def run() -> None:
    """``python -m quadstep.evaluate``: the device count training ran with (before jax loads:
    the compilation cache then has the rollout training's final evaluation compiled), then
    exit with ``main``'s code."""
    devices.configure_host_devices()
    _cli.exit_process(main())
