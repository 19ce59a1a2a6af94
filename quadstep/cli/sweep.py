"""``python -m quadstep.sweep``: train many runs as one compiled program.

The command line of ``quadstep.sweep`` (the function, ``quadstep.runs.sweeping.sweep``): ``--seeds 0-9 --out runs/sweep`` trains
runs/sweep/seed0 ... seed9, each the run directory ``python -m quadstep.train --seed S``
would write; ``--vary ga.mutation_std=0.05,0.1`` makes a run per value and seed
(runs/sweep/run<i>-seed<S>).  ``--resume`` continues every run of --out from its newest
checkpoint.  Bad input is one ``error:`` line with exit code 2, before anything is
written; Ctrl-C checkpoints every run and exits 130.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from quadstep import devices
from quadstep.cli import common as _cli
from quadstep.errors import Interrupted, QuadstepError, RunError
from quadstep.runs import progress

FLAGS = {"outs": "--out", "seeds": "--seeds", "resume": "--resume", "overwrite": "--overwrite",
         "checkpoint_every": "--checkpoint-every", "cache_dir": "--cache-dir", "compact": "--compact"}  # fmt: skip
"""sweep()'s arguments as this command's flags (for its error messages)."""


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(
        "python -m quadstep.sweep",
        "Train many runs (seeds, and values of ga.mutation_std or ga.crossover_rate) as one compiled "
        "program; each run gets the run directory python -m quadstep.train would write.",
        epilog="Any config field can be set for every run with --set SECTION.FIELD=VALUE (repeatable).",
    )
    p.add_argument("--seeds", required=True, help="the runs' seeds: 0-9, 0,3,5 or 0-4,7")
    p.add_argument(
        "--out", required=True, help="directory of the runs (seed<S>, or run<i>-seed<S> with --vary)"
    )
    p.add_argument(
        "--vary", metavar="KEY=V1,V2,...", default=None,
        help="a run per value and seed: ga.mutation_std or ga.crossover_rate (elitist_ga, averaging_ga)",
    )  # fmt: skip
    _cli.add_config_options(p)
    p.add_argument("--overwrite", action="store_true", help="replace runs already in --out")
    p.add_argument("--resume", action="store_true", help="continue the runs in --out (their own config)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="K",
                   help="a checkpoint every K generations (default: every block)")  # fmt: skip
    p.add_argument("--compact", type=float, default=0.5, metavar="F",
                   help="re-form the batch of the runs still evolving once they are at most F of it, "
                        "stopped runs then cost nothing (0: never, one compiled program; default 0.5)")  # fmt: skip
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-video", action="store_true", help="skip each run's best.mp4")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    _cli.add_cache_option(p)
    return p


def _runs(args: argparse.Namespace) -> tuple[list[Any], list[int], list[Path]]:
    """(configs, seeds, run directories) of the command line: a run per --vary value and seed."""
    from quadstep import config as config_mod  # here: jax loads after the devices are set
    from quadstep.runs import rundir
    from quadstep.studies import reproduction

    if args.resume and args.overwrite:
        raise RunError("--resume and --overwrite contradict each other; pass one of them")
    args.seeds = reproduction.parse_seeds(args.seeds)
    key, values = None, [None]
    if args.vary:
        key, eq, text = args.vary.partition("=")
        if not eq or not text:
            raise RunError(f"--vary {args.vary!r}: write KEY=V1,V2,... (e.g. ga.mutation_std=0.05,0.1)")
        values = text.split(",")
    seeds = [s for _ in values for s in args.seeds]
    names = [f"run{i}-seed{s}" for i, s in enumerate(seeds)] if key else [f"seed{s}" for s in seeds]
    outs = [Path(args.out) / n for n in names]
    # --resume: the runs' own config (the first run's; sweep() checks that the others agree)
    cfg = _cli.resolve_config(args, rundir.open_run(outs[0]).cfg if args.resume else None)
    cfgs = [
        cfg if key is None else config_mod.override(cfg, [f"{key}={v}"]) for v in values for _ in args.seeds
    ]
    return cfgs, seeds, outs


def main(argv: list[str] | None = None) -> int:
    return _cli.run_main(_main, argv)


def _main(argv: list[str] | None) -> int:
    started = _cli.process_start() if argv is None else time.time()
    args = build_parser().parse_args(argv)
    from quadstep import config as config_mod  # here: jax loads after the devices are set
    from quadstep.runs import sweeping

    try:
        cfgs, seeds, outs = _runs(args)
        _cli.enable_cache(args)
        with progress.Reporter("quiet" if args.quiet else "lines") as report:
            report(config_mod.describe(cfgs[0]))
            sweeping.sweep(
                cfgs, seeds, outs, resume=args.resume, overwrite=args.overwrite,
                checkpoint_every=args.checkpoint_every, plots=not args.no_plots, video=not args.no_video,
                log=report, argv=["python", "-m", "quadstep.sweep", *(sys.argv[1:] if argv is None else argv)],
                started=started, compact=args.compact,
            )  # fmt: skip
            report(f"wrote {len(outs)} runs in {args.out}")
    except Interrupted as e:
        given = [a for a in (sys.argv[1:] if argv is None else argv) if a not in ("--overwrite", "--resume")]
        hint = shlex.join(["python", "-m", "quadstep.sweep", *given, "--resume"])
        print(f"{e}; resume with: {hint}", file=sys.stderr)
        return e.exit_code
    except QuadstepError as e:
        return _cli.error(e, FLAGS)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return _cli.stop_code()
    except OSError as e:
        return _cli.io_error(e, "once fixed, resume with --resume")
    return 0


def run() -> None:
    """``python -m quadstep.sweep``: one XLA device per core (before jax loads), then exit
    with ``main``'s code."""
    devices.configure_host_devices()
    _cli.exit_process(main())
