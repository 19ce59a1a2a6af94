"""``python -m quadstep.train``: evolve a gait, write a run directory.

The command line around ``quadstep.runner.run``; see that module for what a run
directory holds.  Bad input (a config key or value, an MJCF that does not
parse, an output directory that holds a run, a checkpoint that is corrupt or of
another config or version) is reported in one line on stderr with exit code 2,
before anything is written.  Checkpoints are written every ``--checkpoint-every``
generations; ``--resume RUN_DIR`` continues a killed run bit for bit; Ctrl-C
(SIGINT) or SIGTERM finishes the block in flight, checkpoints, prints how to
resume and exits 130 (143).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from quadstep import devices
from quadstep.runs import progress
from quadstep.runs.checkpoint import CheckpointError
from quadstep.runs.runner import (
    Interrupted,
    UsageError,
    default_cache_dir,
    enable_compilation_cache,
    load_run,
    run,
)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """--help shows each option's default, unless its help already names it or it has none."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is argparse.SUPPRESS:
            return text
        if isinstance(action, argparse._StoreTrueAction):
            return text + " (default: off)"
        if action.default is None or action.default == []:
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    from quadstep.core.config import default_config

    d = default_config()
    p = argparse.ArgumentParser(
        prog="python -m quadstep.train",
        description="Evolve a CPG+ANN gait that walks the quadruped over the step to the goal.",
        formatter_class=HelpFormatter,
        epilog="Any config field can be set with --set SECTION.FIELD=VALUE (repeatable); "
        "--list-keys prints them all with their defaults.",
    )
    p.add_argument(
        "--population",
        type=int,
        default=None,
        help=f"genomes per generation (ga.population; default {d.ga.population})",
    )
    p.add_argument(
        "--generations",
        type=int,
        default=None,
        help=f"generations (ga.generations; default {d.ga.generations})",
    )
    p.add_argument("--seed", type=int, default=None, help="seed of every random draw in the run (default 0)")
    p.add_argument(
        "--strategy",
        default=None,
        help=f"ga.strategy: elitist_ga, simple_ga, gesmr_ga, cma_es, ... (default {d.ga.strategy})",
    )
    p.add_argument("--out", default=None, help="run directory (default: runs/seed<SEED>-<time>)")
    p.add_argument(
        "--config",
        default=None,
        help="JSON config file to start from (e.g. a run's config.json; default: the built-in defaults, "
        "which --list-keys prints); the flags and --set apply on top",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set rollout.n_starts=8",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        default=None,
        help="continue the run in RUN_DIR from its newest checkpoint (its own config and seed); "
        "with --generations N, extend it to N generations",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        metavar="K",
        help="write a checkpoint every K generations (default: every block, ga.generations_per_call)",
    )
    p.add_argument(
        "--devices", type=int, default=0, help="devices to shard over (0: all; on CPU one per core)"
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--no-video", action="store_true", help="skip best.mp4, the video of the best individual at the end"
    )
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print nothing but errors (default: a progress bar on a terminal, a line per block otherwise)",
    )
    p.add_argument(
        "--tensorboard",
        nargs="?",
        const="",
        default=None,
        metavar="DIR",
        help="also log every metric to TensorBoard, in DIR (default when given without DIR: "
        "RUN_DIR/tensorboard); needs the extra: uv sync --extra tensorboard",
    )
    p.add_argument(
        "--cache-dir",
        default=None,
        help="persistent compilation cache (default ~/.cache/quadstep/jax; '' disables)",
    )
    p.add_argument(
        "--list-keys", action="store_true", help="print every config key with its default and exit"
    )
    return p


def resolve_config(args, base=None):
    """The config of args: --config (or ``base``, or the defaults), then the flags, then --set."""
    from quadstep.core import config as config_mod

    if args.config:
        cfg = config_mod.load(args.config)
    else:
        cfg = base if base is not None else config_mod.default_config()
    flags = {
        "ga.population": args.population,
        "ga.generations": args.generations,
        "ga.strategy": args.strategy,
    }
    cfg = config_mod.replace(cfg, {k: v for k, v in flags.items() if v is not None})
    cfg = config_mod.override(cfg, args.overrides)
    config_mod.validate(cfg)
    return cfg


def one_line(text: str) -> str:
    """A message of several lines (MuJoCo's XML errors) as one: joined by '; '."""
    msg = ""
    for line in filter(None, (part.strip() for part in text.splitlines())):
        msg += ("" if not msg else " " if msg.endswith(":") else "; ") + line
    return msg


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep.core import config as config_mod
    from quadstep.core.world import WorldError

    if args.list_keys:
        d = config_mod.to_dict(config_mod.default_config())
        for sec, fields in d.items():
            for k, v in fields.items():
                print(f"{sec}.{k} = {json.dumps(v)}")
        return 0
    out = None
    try:
        if args.resume:
            if args.overwrite:
                raise UsageError("--resume and --overwrite contradict each other; pass one of them")
            if args.out and Path(args.out).resolve() != Path(args.resume).resolve():
                raise UsageError("--resume RUN_DIR continues RUN_DIR; drop --out")
            saved = load_run(args.resume)
            # flags given with --resume must agree with the run's config (run() says what differs)
            cfg = resolve_config(args, base=saved.cfg)
            seed = saved.seed if args.seed is None else args.seed
            out = Path(args.resume)
        else:
            cfg = resolve_config(args)
            seed = 0 if args.seed is None else args.seed
            out = Path(args.out or f"runs/seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}")
        enable_compilation_cache(default_cache_dir() if args.cache_dir is None else args.cache_dir)
        tb = None if args.tensorboard is None else (args.tensorboard or out / "tensorboard")
        with progress.Reporter("quiet" if args.quiet else "auto", tensorboard=tb) as report:
            report(progress.config_text(cfg))
            run(
                cfg,
                seed,
                out,
                overwrite=args.overwrite,
                resume=bool(args.resume),
                checkpoint_every=args.checkpoint_every,
                plots=not args.no_plots,
                video=not args.no_video,
                n_devices=args.devices or None,
                log=report,
                argv=["python", "-m", "quadstep.train", *(sys.argv[1:] if argv is None else argv)],
            )
            report(progress.files_text(out))
            report(f"watch it walk: python -m quadstep.evaluate {out}")
    except (
        config_mod.ConfigError,
        UsageError,
        WorldError,
        CheckpointError,
        progress.TensorBoardMissing,
    ) as e:
        print(f"error: {one_line(str(e))}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(str(e), file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        hint = (
            f"; resume with: python -m quadstep.train --resume {out}"
            if out and (out / "config.json").is_file()
            else ""
        )
        print(f"interrupted{hint}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    devices.configure_host_devices()
    sys.exit(main())
