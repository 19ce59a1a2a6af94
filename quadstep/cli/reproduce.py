"""``python -m quadstep.reproduce`` (= ``python experiments/reproduce_paper.py``): the paper's
result over many seeds, as ``quadstep.studies.reproduction.reproduce`` makes it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from quadstep import devices
from quadstep.cli import common as _cli
from quadstep.errors import Interrupted, QuadstepError

FLAGS = {"seeds": "--seeds", "out": "--out", "force": "--force", "cache_dir": "--cache-dir"}
"""reproduce()'s arguments as this command's flags (for its error messages)."""


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(
        "python experiments/reproduce_paper.py",
        "Train N seeds and tabulate whether each evolved gait climbs the step to the goal.",
    )
    p.add_argument("--seeds", default="0-9", help="seeds: a range 0-9 or a list 1,4,7")
    p.add_argument("--out", default="runs/reproduce", help="directory for the seeds' runs and the results")
    _cli.add_config_options(p, config_help="JSON config to train with (default: the default config)")
    p.add_argument(
        "--force",
        action="store_true",
        help="retrain every seed, replacing the run its directory holds (finished or not, of any config or seed)",
    )
    p.add_argument("--no-native", action="store_true", help="skip the native-MuJoCo judgement")
    p.add_argument("--devices", type=int, default=0, help="devices to shard over (0: all)")
    _cli.add_cache_option(p)
    p.add_argument("--table-only", action="store_true", help="only rebuild the table and figures from OUT")
    p.add_argument(
        "--sweep",
        action="store_true",
        help="train the seeds as one compiled program (python -m quadstep.sweep; with the native "
        "engine the same runs, bit for bit); each seed's wall time is then the whole sweep's",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    # a seed's training prints how to resume; the same command resumes
    return _cli.run_main(
        _main, argv, interrupted=_cli.RESUMABLE, io_hint="once fixed, run the same command again to continue"
    )


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    devices.configure_host_devices()
    from quadstep.studies import reproduction  # here: jax loads after the devices are set

    try:
        seeds = reproduction.parse_seeds(args.seeds)
        cfg = _cli.resolve_config(args)
        _cli.enable_cache(args)
        reproduction.reproduce(
            cfg, seeds, args.out, force=args.force, native=not args.no_native,
            n_devices=args.devices or None, table_only=args.table_only, sweep=args.sweep,
        )  # fmt: skip
    except Interrupted as e:
        print(
            f"interrupted at generation {e.generation}/{e.total} of {e.out}, checkpoint written; "
            "run the same command again to resume it",
            file=sys.stderr,
        )
        return e.exit_code
    except QuadstepError as e:
        return _cli.error(e, FLAGS)
    out = Path(args.out)
    print((out / "results.md").read_text())
    names = ("results.csv", "results.md", "fig2_paths.png", "fig3_joint2.png")
    print("wrote " + ", ".join(str(out / n) for n in names))
    return 0


def run() -> None:
    """``python -m quadstep.reproduce``: exit with ``main``'s code (it configures the devices)."""
    _cli.exit_process(main())
