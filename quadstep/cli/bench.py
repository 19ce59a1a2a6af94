"""``python -m quadstep.bench``: how fast a generation is, MJX beside native MuJoCo, in one run.

The command line only: its flags, their translation into ``quadstep.perf``'s
settings, and ``main``.  What is timed and how is in ``quadstep.perf.study``
(the whole benchmark), ``quadstep.perf.timing`` (each timed item) and
``quadstep.perf.tuning`` (``--tuning``, solver settings for speed and quality);
nothing is asserted, the figures are printed, and written as JSON with
``--json FILE``.  The hidden ``--compile-probe`` is the fresh process the
warm-start figure times (``timing.warm_start`` starts it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING

from quadstep import devices
from quadstep.cli import common as _cli
from quadstep.errors import BenchError, ConfigError, WorldError

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.perf.study import BenchSettings
    from quadstep.perf.tuning import TuningSettings

DEFAULT_SCALING_POPULATIONS = (64, 256, 1024, 4096)
DEFAULT_SCALING_SECONDS = (0.5, 2.0, 8.0)
FLAGS = {"genome": "--genome", "n_devices": "--devices"}
"""Python argument names in library messages -> this command's flags."""


def build_parser() -> argparse.ArgumentParser:
    """The bench's flags (``--compile-probe`` is hidden: the warm-start probe's own mode)."""
    p = _cli.parser(
        "python -m quadstep.bench",
        "Time generation evaluation with MJX and with native MuJoCo side by side.",
    )
    p.add_argument("--population", type=int, default=None, help="genomes (default: ga.population)")
    p.add_argument("--starts", type=int, default=None, help="starts per genome (default: rollout.n_starts)")
    p.add_argument(
        "--seconds", type=float, default=None, help="episode length, s (default: rollout.episode_seconds)"
    )
    p.add_argument("--repeats", type=int, default=3, help="timed calls per figure (median), after a warm-up")
    p.add_argument(
        "--scaling-populations",
        default=",".join(map(str, DEFAULT_SCALING_POPULATIONS)),
        help="populations of the scaling rows ('' for none)",
    )
    p.add_argument(
        "--scaling-seconds",
        default=",".join(map(str, DEFAULT_SCALING_SECONDS)),
        help="episode lengths (s) of the episode-length rows ('' for none)",
    )
    p.add_argument(
        "--scaling-episode", type=float, default=0.5, help="episode length (s) of the population rows"
    )
    p.add_argument("--devices", type=int, default=0, help="MJX devices (0: all; on CPU one per core)")
    p.add_argument("--nthread", type=int, default=0, help="native threads (0: one per core)")
    p.add_argument("--no-native", action="store_true", help="skip the native MuJoCo peer")
    p.add_argument("--no-profile", action="store_true", help="skip the physics-only profile rows")
    p.add_argument(
        "--terrain", action="store_true", help="also time a terrain drawn per episode beside the fixed step"
    )
    # not _cli.add_cache_option: here the default is a fresh cache, so that 'cold' is cold
    p.add_argument(
        "--cache-dir",
        default=None,
        help="persistent compilation cache (default: a fresh temporary one, so that 'cold' is cold)",
    )
    _cli.add_set_option(p, example="world.iterations=2")
    p.add_argument("--quick", action="store_true", help="a small smoke run: population 32, 1 s, 2 repeats")
    p.add_argument("--json", dest="json_path", default=None, metavar="FILE", help="also write the results")
    _add_tuning_options(p)
    p.add_argument("--compile-probe", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--engine", default="mjx", help=argparse.SUPPRESS)  # the probe's engine
    return p


def _add_tuning_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tuning",
        action="store_true",
        help="instead: compare MJX settings (line search, joint limits, timestep, ...) for speed and quality",
    )
    p.add_argument(
        "--genome", default=None, help="--tuning: judge the gait of this best.npz (default: prior mean)"
    )
    p.add_argument("--tuning-starts", type=int, default=8, help="--tuning: held-out starts per setting")
    p.add_argument(
        "--tuning-episode", type=float, default=15.0, help="--tuning: episode length (s) of the quality runs"
    )
    p.add_argument(
        "--tuning-settings",
        default="",
        help="--tuning: comma-separated indices into the settings (default: all)",
    )


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise BenchError(f"{what}={text!r}: expected comma-separated numbers, e.g. 64,256") from None


def resolve(args: argparse.Namespace) -> tuple[Config, list[int], list[float]]:
    """(config, scaling populations, scaling seconds) from the arguments.

    Not ``_cli.resolve_config``: the elites are fitted to the population after
    --set (a small --population must not fail on the default elites), then validated.
    """
    from quadstep import config as config_mod  # here: jax loads after the devices are set

    cfg = config_mod.default_config()
    upd = {"ga.generations_per_call": 1}
    if args.quick:
        upd.update({"ga.population": 32, "rollout.episode_seconds": 1.0})
    if args.population is not None:
        upd["ga.population"] = args.population
    if args.starts is not None:
        upd["rollout.n_starts"] = args.starts
    if args.seconds is not None:
        upd["rollout.episode_seconds"] = args.seconds
    cfg = config_mod.replace(cfg, upd)
    cfg = config_mod.override(cfg, args.overrides)
    if cfg.ga.elites >= cfg.ga.population:
        cfg = config_mod.replace(cfg, {"ga.elites": max(0, cfg.ga.population // 4)})
    config_mod.validate(cfg)
    if args.repeats < 1:
        raise BenchError(f"--repeats={args.repeats} must be >= 1")
    pops = [int(x) for x in _floats(args.scaling_populations, "--scaling-populations")]
    secs = _floats(args.scaling_seconds, "--scaling-seconds")
    if any(p < 2 for p in pops) or any(s <= 0 for s in secs):
        raise BenchError("scaling populations must be >= 2 and scaling seconds > 0")
    return cfg, pops, secs


def bench_settings(args: argparse.Namespace) -> BenchSettings:
    """The arguments as ``perf.study.BenchSettings`` (--quick's 2 repeats unless --repeats is given)."""
    from quadstep.perf.study import BenchSettings  # here: jax loads after the devices are set

    cfg, pops, secs = resolve(args)
    return BenchSettings(
        cfg=cfg,
        repeats=2 if args.quick and args.repeats == 3 else args.repeats,
        scaling_populations=tuple(pops),
        scaling_seconds=tuple(secs),
        scaling_episode=args.scaling_episode,
        n_devices=args.devices or None,
        nthread=args.nthread,
        native=not args.no_native,
        profile=not args.no_profile,
        terrain=args.terrain,
        cache_dir=args.cache_dir,
    )


def tuning_settings(args: argparse.Namespace) -> TuningSettings:
    """The arguments as ``perf.tuning.TuningSettings``, the --genome file read."""
    from quadstep.perf import tuning  # here: jax loads after the devices are set

    cfg, _, _ = resolve(args)
    genome, source = tuning.load_genome(args.genome, cfg)
    pick = tuple(int(x) for x in _floats(args.tuning_settings, "--tuning-settings"))
    if any(not 0 <= i < len(tuning.TUNING) for i in pick):
        raise BenchError(
            f"--tuning-settings={args.tuning_settings}: indices go from 0 to {len(tuning.TUNING) - 1}"
        )
    return tuning.TuningSettings(
        cfg=cfg,
        genome=genome,
        genome_source=source,
        starts=args.tuning_starts,
        episode_s=args.tuning_episode,
        settings=pick,
        repeats=args.repeats,
        n_devices=args.devices or None,
        nthread=args.nthread,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the bench (or --tuning, or the hidden --compile-probe); 0, or 2 for bad input."""
    args = build_parser().parse_args(argv)
    if args.compile_probe:
        t0 = time.perf_counter()  # the probe's clock: a fresh process's imports are in its figures
        from quadstep.perf.timing import compile_probe  # here: jax loads once the devices are set

        print(json.dumps(compile_probe(sys.stdin, args.cache_dir, args.devices or None, args.engine, t0)))
        return 0
    from quadstep.perf import report, study, tuning  # here: jax loads after the devices are set

    try:
        res = tuning.tuning(tuning_settings(args)) if args.tuning else study.run(bench_settings(args))
    except (BenchError, ConfigError, WorldError) as e:
        return _cli.error(e, FLAGS)
    if args.json_path:
        report.write_json(res, args.json_path)
        print(f"\nwrote {args.json_path}")
    return 0


def run() -> None:
    """``python -m quadstep.bench``: one XLA device per core (before jax loads), then exit
    with ``main``'s code."""
    devices.configure_host_devices()
    sys.exit(main())
