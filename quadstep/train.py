"""``python -m quadstep.train``: evolve a gait, write a run directory.

The command line around ``quadstep.runner.run``; see that module for what a run
directory holds.  Bad input (a config key or value, an MJCF that does not
parse, an output directory that holds a run) is reported in one line on stderr
with exit code 2, before anything is written.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from quadstep import devices
from quadstep.runner import UsageError, default_cache_dir, enable_compilation_cache, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m quadstep.train",
        description="Evolve a CPG+ANN gait that walks the quadruped over the step to the goal.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="Any config field can be set with --set SECTION.FIELD=VALUE (repeatable); "
        "--list-keys prints them all with their defaults.",
    )
    p.add_argument(
        "--population", type=int, default=None, help="genomes per generation (ga.population; default 128)"
    )
    p.add_argument("--generations", type=int, default=None, help="generations (ga.generations; default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw in the run")
    p.add_argument(
        "--strategy", default=None, help="ga.strategy: elitist_ga (default), simple_ga, gesmr_ga, cma_es, ..."
    )
    p.add_argument("--out", default=None, help="run directory (default: runs/seed<SEED>-<time>)")
    p.add_argument("--config", default=None, help="JSON config file (e.g. a run's config.json) to start from")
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
        "--devices", type=int, default=0, help="devices to shard over (0: all; on CPU one per core)"
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--cache-dir",
        default=None,
        help="persistent compilation cache (default ~/.cache/quadstep/jax; '' disables)",
    )
    p.add_argument(
        "--list-keys", action="store_true", help="print every config key with its default and exit"
    )
    return p


def resolve_config(args):
    from quadstep import config as config_mod

    cfg = config_mod.load(args.config) if args.config else config_mod.default_config()
    flags = {
        "ga.population": args.population,
        "ga.generations": args.generations,
        "ga.strategy": args.strategy,
    }
    cfg = config_mod.replace(cfg, {k: v for k, v in flags.items() if v is not None})
    cfg = config_mod.override(cfg, args.overrides)
    config_mod.validate(cfg)
    return cfg


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep import config as config_mod
    from quadstep.world import WorldError

    if args.list_keys:
        d = config_mod.to_dict(config_mod.default_config())
        for sec, fields in d.items():
            for k, v in fields.items():
                print(f"{sec}.{k} = {json.dumps(v)}")
        return 0
    try:
        cfg = resolve_config(args)
        out = Path(args.out or f"runs/seed{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
        enable_compilation_cache(default_cache_dir() if args.cache_dir is None else args.cache_dir)
        run(
            cfg,
            args.seed,
            out,
            overwrite=args.overwrite,
            plots=not args.no_plots,
            n_devices=args.devices or None,
            argv=["python", "-m", "quadstep.train", *(sys.argv[1:] if argv is None else argv)],
        )
    except (config_mod.ConfigError, UsageError, WorldError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    devices.configure_host_devices()
    sys.exit(main())
