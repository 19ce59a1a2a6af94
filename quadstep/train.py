"""``python -m quadstep.train``: evolve a gait, write a run directory.

A run directory holds:
  config.json   the resolved config (reload it with ``--config``)
  run.json      seed, command, versions, devices, timings
  metrics.csv   one row per generation (fitness best/mean/std, distances, speed)
  best.npz      the best genome (``np.load(path, allow_pickle=False)``)
  summary.json  the best genome re-evaluated: from its own training starts (the
                gap to the recorded fitness) and from held-out starts (success)
  fitness.png, path.png, joint2.png   the plots (paper Figs. 2 and 3)

jax is imported only inside functions: on CPU, XLA's device count must be set
(``devices.configure_host_devices``) before the first import of jax.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from quadstep import __version__, devices

RUN_FILES = (
    "config.json",
    "run.json",
    "metrics.csv",
    "best.npz",
    "summary.json",
    "fitness.png",
    "path.png",
    "joint2.png",
)
METRIC_FIELDS = (
    "generation",
    "best",
    "mean",
    "std",
    "best_ever",
    "best_final_distance",
    "best_reached",
    "reached",
    "fallen",
    "unstable",
    "wall_s",
    "env_steps_per_s",
)


class UsageError(ValueError):
    """Bad input from the user: reported in one line, exit code 2."""


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"quadstep": __version__, "python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "absent"
    return out


def prepare_run_dir(out: Path, overwrite: bool) -> None:
    """Create out, refusing one that holds a run unless overwrite (then clear our files)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    existing = [f for f in RUN_FILES if (out / f).exists()]
    if existing and not overwrite:
        raise UsageError(
            f"{out} already holds a run ({', '.join(existing[:3])}...); "
            "choose another --out, or pass --overwrite to replace it"
        )
    out.mkdir(parents=True, exist_ok=True)
    for f in existing:
        (out / f).unlink()
    if overwrite and (out / "checkpoints").is_dir():
        shutil.rmtree(out / "checkpoints")


def enable_compilation_cache(path: str | None) -> None:
    """JAX's persistent compilation cache, so a second run of the same shapes skips compiling."""
    import jax

    if not path:
        return
    Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def default_cache_dir() -> str:
    import os

    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return os.environ.get("QUADSTEP_CACHE_DIR", str(Path(base) / "quadstep" / "jax"))


@dataclass
class RunResult:
    out: Path
    summary: dict


def _fmt_time(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def run(
    cfg,
    seed: int,
    out: str | Path,
    *,
    overwrite: bool = False,
    plots: bool = True,
    n_devices: int | None = None,
    log: Callable[[str], None] = print,
    argv: list[str] | None = None,
) -> RunResult:
    """Evolve with cfg and seed; write the run directory ``out``; return its summary."""
    import jax
    import numpy as np

    from quadstep import config as config_mod
    from quadstep import evolve, rollout
    from quadstep import world as world_mod
    from quadstep._mjx import mjx

    config_mod.validate(cfg)
    world = world_mod.load(cfg.world)  # before touching out: a bad MJCF writes nothing
    evolve.make_strategy(cfg.ga, cfg.ann.n_genes)
    out = Path(out)
    prepare_run_dir(out, overwrite)
    config_mod.save(cfg, out / "config.json")

    batch, replicated = devices.batch_shardings(n_devices)
    n_dev = 1 if batch is None else batch.mesh.size
    episodes = cfg.ga.population * cfg.rollout.n_starts
    if episodes % n_dev:
        raise UsageError(
            f"population x starts = {episodes} episodes do not split over {n_dev} devices; "
            f"make it a multiple of {n_dev} (or pass --devices 1)"
        )
    meta = {
        "seed": seed,
        "argv": argv if argv is not None else sys.argv,
        "versions": versions(),
        "devices": [str(d) for d in jax.local_devices()[:n_dev]],
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "episode_steps": rollout.n_steps(cfg),
    }
    put = (lambda x: jax.device_put(x, replicated)) if replicated is not None else (lambda x: x)
    mx = put(mjx.put_model(world.model))
    evolver = evolve.Evolver(world, cfg, seed, sharding=batch, replicated=replicated)
    state = put(evolver.init())
    total = np.int32(cfg.ga.generations)

    t0 = time.perf_counter()
    block = evolver.block.lower(mx, state, total).compile()
    meta["compile_s"] = round(time.perf_counter() - t0, 2)
    log(
        f"quadstep {__version__}: seed {seed}, population {cfg.ga.population} x {cfg.rollout.n_starts} "
        f"starts, {cfg.ga.generations} generations of {rollout.n_steps(cfg)} steps on {n_dev} "
        f"device(s); compiled in {meta['compile_s']:.1f} s -> {out}"
    )

    steps_per_gen = episodes * rollout.n_steps(cfg)
    metrics: list[dict] = []
    gen_walls: list[float] = []
    with open(out / "metrics.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=METRIC_FIELDS)
        writer.writeheader()
        t_run = time.perf_counter()
        while int(state.generation) < cfg.ga.generations:
            t = time.perf_counter()
            state, m = block(mx, state, total)
            m = jax.device_get(m)
            wall = time.perf_counter() - t
            n = min(cfg.ga.generations_per_call, cfg.ga.generations - int(m.generation[0]))
            per_gen = wall / n
            gen_walls.append(per_gen)
            for j in range(n):
                row = {f: np.asarray(getattr(m, f)[j]).item() for f in m._fields}
                row.update(wall_s=round(per_gen, 4), env_steps_per_s=round(steps_per_gen / per_gen))
                writer.writerow(row)
                metrics.append(row)
            fh.flush()
            last = metrics[-1]
            left = (cfg.ga.generations - last["generation"] - 1) * float(np.median(gen_walls))
            log(
                f"gen {last['generation'] + 1:4d}/{cfg.ga.generations}  best {last['best']:8.1f}  "
                f"mean {last['mean']:7.1f}  best-ever {last['best_ever']:8.1f}  "
                f"dist {last['best_final_distance']:.2f} m  "
                f"{steps_per_gen / per_gen / 1000:6.1f}k steps/s  left {_fmt_time(left)}"
            )
        run_s = time.perf_counter() - t_run

    best = np.asarray(state.best_genome)
    best_fit = float(state.best_fitness)
    best_gen = int(state.best_generation)
    np.savez(out / "best.npz", genome=best, fitness=best_fit, generation=best_gen, seed=seed)
    meta.update(
        run_s=round(run_s, 2),
        generations=cfg.ga.generations,
        median_env_steps_per_s=round(float(np.median([r["env_steps_per_s"] for r in metrics]))),
    )
    summary = final_evaluation(world, cfg, seed, best, best_fit, best_gen, out, plots, metrics)
    summary["run"] = {k: meta[k] for k in ("compile_s", "run_s", "median_env_steps_per_s")}
    meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    (out / "run.json").write_text(json.dumps(meta, indent=2) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    h = summary["heldout"]
    log(
        f"done in {_fmt_time(run_s)}: best E {best_fit:.1f} (generation {best_gen}; re-run alone "
        f"{summary['reevaluation']['fitness']:.1f}), held-out success {h['successes']}/{h['starts']}, "
        f"final distance {h['median_final_distance']:.2f} m (started {world.start_distance:.2f} m); "
        f"wrote {out}"
    )
    return RunResult(out, summary)


def final_evaluation(world, cfg, seed, best, best_fit, best_gen, out: Path, plots: bool, metrics) -> dict:
    """Re-evaluate the best genome, judge it on held-out starts, draw the plots."""
    import jax.numpy as jnp
    import numpy as np

    from quadstep import analysis, rollout
    from quadstep import plots as plots_mod
    from quadstep import success as success_mod

    an = analysis.Analyser(world, cfg)
    own = an.evaluate(best, an.training_starts(seed, best_gen))
    re_fit = float(rollout.aggregate(cfg, jnp.asarray(own.summary.fitness)[None])[0])
    held = an.evaluate(best, an.heldout_starts(seed))
    ok = held.success
    orders = ["-".join(success_mod.climb_order(held.trajectory.contact_step[i])) for i in range(len(ok))]
    summary = {
        "best_fitness": best_fit,
        "best_generation": best_gen,
        "start_distance": world.start_distance,
        "reevaluation": {
            "fitness": re_fit,
            "gap": re_fit - best_fit,
            "note": "the best genome re-run alone from its generation's starts; a gap is float32 "
            "batch-layout noise amplified by the gait's sensitivity",
        },
        "heldout": {
            "starts": int(len(ok)),
            "successes": int(ok.sum()),
            "success_rate": float(ok.mean()),
            "succeeded": bool(ok.mean() >= cfg.success.rate),
            "median_final_distance": float(np.median(held.summary.final_distance)),
            "mean_fitness": float(held.summary.fitness.mean()),
            "fallen": int(held.summary.fallen.sum()),
            "unstable": int(held.summary.unstable.sum()),
            "median_steps_to_goal": (
                float(np.median(held.summary.steps_to_goal[held.summary.reached]))
                if held.summary.reached.any()
                else None
            ),
            "climb_orders": orders,
            "front_hind_j2_ratio": plots_mod.amplitude_ratio(
                held.trajectory.qpos_joints[0], held.trajectory.active[0]
            ),
        },
    }
    if plots and metrics:
        plots_mod.fitness_curve(metrics, out / "fitness.png")
        plots_mod.path_top_view(
            world,
            held.trajectory.pos,
            held.trajectory.active,
            out / "path.png",
            title=f"Best individual from {len(ok)} held-out starts: {int(ok.sum())} succeed",
        )
        pick = int(np.argmax(ok)) if ok.any() else 0
        plots_mod.joint2_angles(
            held.trajectory.qpos_joints[pick],
            held.trajectory.active[pick],
            out / "joint2.png",
            world.cfg.timestep,
        )
    return summary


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
