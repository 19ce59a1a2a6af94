"""One evolution run: compile, loop over generation blocks, write the run directory.

The run directory holds:
  config.json   the resolved config (reload it with ``--config``)
  run.json      seed, command, versions, devices, timings
  metrics.csv   one row per generation (fitness best/mean/std, distances, speed)
  best.npz      the best genome (``np.load(path, allow_pickle=False)``)
  summary.json  the best genome re-evaluated (``quadstep.report``)
  fitness.png, path.png, joint2.png   the plots (paper Figs. 2 and 3)

jax is imported inside functions: on CPU, XLA's device count must be set
(``devices.configure_host_devices``) before the first import of jax, and the
CLI imports this module first.
"""

from __future__ import annotations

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
    from quadstep.report import final_evaluation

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
