"""The whole benchmark, as ``python -m quadstep.bench`` runs it: MJX beside native MuJoCo.

``run`` times, each as the median of ``repeats`` calls after one warm-up call
(``timing.measure``, round-robin):

* **MJX**: the training step itself (``evolve.Evolver.block``, one generation
  per call: ask, evaluate, tell), sharded over every local device.  Also its
  compile time, cold (an empty persistent cache) and warm (a fresh process that
  finds the cache: import, trace, load), and the memory XLA's buffer
  assignment gives the compiled generation (arguments + outputs + temporaries:
  on CPU this is the peak the generation allocates; on a GPU also the device's
  own peak counter).
* **native**: the native training step (``evolve.Evolver`` with
  ``engine="native"``, ``quadstep.engines.native``): the same MJCF and settings on
  native MuJoCo (float64, ``mujoco.batch.Batch`` on every core), the model's step
  compiled into MuJoCo's threads, no JAX call inside the episode; the engine
  ``rollout.engine="auto"`` trains with on CPU.  Its time is split into the physics
  (with the controller inside it) and the rest.
* **profile**: the physics alone (no controller, constant targets) in both
  engines, to show where each one's time goes.  The native one-call row (the
  whole episode in one ``Batch.step``) is the open-loop ceiling: what this
  machine can do for this model; ``train_over_open_loop`` is the default
  engine's training step over it.
* **scaling**: rows over population (short episodes) and over episode length
  (memory must not grow with it).
* **terrain** (``--terrain``): the training step with a terrain drawn per episode
  (``rollout.random_terrain``: new values of the model's fields, the same compiled code)
  beside the fixed step, in each engine, timed round-robin in one group.

env-steps/s counts every episode's every step (population x starts x steps /
seconds): both engines run all of them.  Nothing here is asserted; the figures
are logged and returned as one JSON-ready dict.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import jax

from quadstep import config as config_mod
from quadstep import devices, engines
from quadstep.model import rollout
from quadstep.model import world as world_mod
from quadstep.perf import report
from quadstep.perf.timing import machine, measure, prepare_generation, prepare_physics, warm_start

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World

Log = Callable[[str], Any]


@dataclass(frozen=True)
class BenchSettings:
    """What the benchmark runs.

    cfg: the generation timed (population, starts, episode length, world settings).
    repeats: timed calls per figure (median), after a warm-up.
    scaling_populations: populations of the scaling rows; scaling_episode: their episode length, s.
    scaling_seconds: episode lengths (s) of the episode-length rows.
    n_devices: MJX devices (None: all).  nthread: native threads (0: one per core).
    native, profile: also time the native peer, and the physics-only rows.
    terrain: also time the drawn-terrain rows beside the fixed step.
    cache_dir: persistent compilation cache (None: a fresh temporary one, so that 'cold' is cold).
    """

    cfg: Config
    repeats: int = 3
    scaling_populations: tuple[int, ...] = ()
    scaling_seconds: tuple[float, ...] = ()
    scaling_episode: float = 0.5
    n_devices: int | None = None
    nthread: int = 0
    native: bool = True
    profile: bool = True
    terrain: bool = False
    cache_dir: str | None = None


def run(s: BenchSettings, log: Log = print) -> dict[str, Any]:
    """Time the generation of ``s.cfg`` in MJX and native MuJoCo, then the scaling rows.

    Returns the JSON document: machine, config, cache_dir, main (a row per timed
    item; the MJX row has warm_start), mjx_over_native(_cpu) when native ran, scaling.
    """
    tmp = None
    cache_dir = s.cache_dir
    if cache_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="quadstep-bench-cache-")
        cache_dir = tmp.name
    devices.enable_compilation_cache(cache_dir)
    world = world_mod.load(s.cfg.world)
    res = {"machine": machine(), "config": config_mod.to_dict(s.cfg), "cache_dir": cache_dir}
    log(report.machine_line(res["machine"], jax.__version__))
    log(report.generation_line(s.cfg, rollout.n_steps(s.cfg), s.repeats))
    res.update(_main_rows(world, s, cache_dir, log))
    if s.terrain:
        res["terrain"] = _terrain_rows(world, s, log)
    res["scaling"] = _scaling(world, s, log)
    res["machine"]["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    if tmp is not None:
        tmp.cleanup()
    return res


def _nthread(s: BenchSettings) -> int:
    return s.nthread or devices.cpu_count()


def _main_rows(world: World, s: BenchSettings, cache_dir: str, log: Log) -> dict[str, Any]:
    """The main rows (the MJX and native training steps, physics only), the warm starts,
    logged; main, the ratios, default_engine."""
    default = engines.resolve("auto")
    items = [prepare_generation(world, s.cfg, s.n_devices, "mjx")]
    if s.native:
        items.append(prepare_generation(world, s.cfg, s.n_devices, "native"))
    if s.profile:
        items.extend(prepare_physics(world, s.cfg, s.n_devices, _nthread(s)))
    rows = measure(items, s.repeats)
    by = {r["engine"]: r for r in rows}
    res: dict[str, Any] = {"default_engine": default}
    for engine in ("mjx", "native"):
        if engine not in by:
            continue
        r = by[engine]
        label = f"MJX, {r['devices']} device(s)" if engine == "mjx" else f"native, {r['threads']} threads"
        log(report.row_line(label, r))
        if engine == "native":  # the controller runs inside the physics' calls
            log(
                f"  native split: physics with the controller in its threads {r['physics_s']:.2f} s, the rest {r['host_s']:.2f} s"
            )
        # a fresh process, so that the cache (not this process's memory) is what makes it warm
        r["warm_start"] = warm_start(config_mod.to_dict(s.cfg), cache_dir, r["devices"], engine)
        log(report.warm_start_line(r, r["warm_start"]))
    if "native" in by:
        mj, nt = by["mjx"], by["native"]
        res["mjx_over_native"] = mj["env_steps_per_s"] / nt["env_steps_per_s"]
        res["mjx_over_native_cpu"] = mj["env_steps_per_cpu_s"] / nt["env_steps_per_cpu_s"]
    for r in rows:
        if "physics only" in r["engine"]:
            log(report.row_line(r["engine"], r))
    if "native" in by:
        log(report.ratio_line(res))
    trains = by.get(default, by["mjx"])
    res["warm_start_s"] = trains["warm_start"].get("total_s")
    ceiling = by.get(OPEN_LOOP_CEILING)
    if ceiling is not None:
        res["train_over_open_loop"] = trains["env_steps_per_s"] / ceiling["env_steps_per_s"]
        log(report.ceiling_line(res, trains["engine"]))
    res["main"] = rows
    return res


OPEN_LOOP_CEILING = "native physics only, one call"
"""The row of the open-loop ceiling: bare native physics, the whole episode in one
``mujoco.batch`` call on every thread, constant controls: what this machine can do for this model."""


def _scaling(world: World, s: BenchSettings, log: Log) -> list[dict[str, Any]]:
    """The rows over population (short episodes), then over episode length, logged."""
    cfg = s.cfg
    k = cfg.rollout.n_starts
    scaling = []
    if s.scaling_populations:
        log(f"\nscaling over population ({k} starts, {s.scaling_episode} s episodes):")
    for pop in s.scaling_populations:
        c = config_mod.replace(
            cfg,
            {
                "ga.population": pop,
                "rollout.episode_seconds": s.scaling_episode,
                "ga.elites": min(cfg.ga.elites, pop // 4),
            },
        )
        scaling.extend(_scaling_row(world, c, "population", pop, s, log))
    if s.scaling_seconds:
        log(f"\nscaling over episode length (population {cfg.ga.population} x {k} starts):")
    for sec in s.scaling_seconds:
        c = config_mod.replace(cfg, {"rollout.episode_seconds": sec})
        scaling.extend(_scaling_row(world, c, "episode_s", sec, s, log))
    return scaling


def _scaling_row(world: World, cfg: Config, key: str, value: float, s: BenchSettings, log: Log) -> list[dict]:
    """MJX (and native) timed for one scaling point; each row tagged ``key: value``."""
    items = [prepare_generation(world, cfg, s.n_devices, "mjx")]
    if s.native:
        items.append(prepare_generation(world, cfg, s.n_devices, "native"))
    rows = measure(items, s.repeats)
    for r in rows:
        r[key] = value
    log(report.scaling_line(key, value, rows))
    return rows


def _terrain_rows(world: World, s: BenchSettings, log: Log) -> dict[str, Any]:
    """Each engine's training step on the fixed step and with a terrain drawn per episode,
    timed round-robin together; the rows and drawn over fixed (env-steps/s), logged."""
    drawn_cfg = config_mod.replace(s.cfg, {"rollout.random_terrain": True})
    engines = ("mjx", "native") if s.native else ("mjx",)
    items = []
    for engine in engines:
        for name, cfg in (("fixed step", s.cfg), ("drawn terrain", drawn_cfg)):
            t = prepare_generation(world, cfg, s.n_devices, engine)
            items.append(t._replace(name=f"{engine}, {name}"))
    rows = measure(items, s.repeats)
    log("\nper-episode terrain (a step height and place drawn for every episode) beside the fixed step:")
    ratios = {}
    for engine in engines:
        fixed, drawn = (r for r in rows if r["engine"].startswith(engine + ","))
        ratios[engine] = drawn["env_steps_per_s"] / fixed["env_steps_per_s"]
        log(report.row_line(f"  {fixed['engine']}", fixed))
        log(report.row_line(f"  {drawn['engine']}", drawn) + f"  drawn/fixed {ratios[engine]:.3f}")
    return {"rows": rows, "drawn_over_fixed": ratios}
