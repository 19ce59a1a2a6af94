"""What the bench times, and the facts it records beside the times.

A generation is population x starts episodes of the full loop: sensors -> ANN
-> CPG -> servo targets -> physics -> eq 9 and the episode rules.  Each timed
item (``Timed``) is one call of something: the MJX training step, the native
MuJoCo peer, or the physics alone in either engine; ``measure`` times them
round-robin and reports medians.  Also here: the machine's facts, the memory
XLA assigns a compiled call, and the warm-start probe (a fresh process that
compiles the training step from the persistent cache).

The warm-start probe's clock starts before its command imports this module.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, TextIO

import jax
import mujoco.batch
import numpy as np

from quadstep import _mjx, devices
from quadstep import config as config_mod
from quadstep._mjx import mjx
from quadstep.errors import BenchError
from quadstep.evolve import generation as evolve
from quadstep.model import ann, rollout
from quadstep.model import world as world_mod

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World

PROBE_COMMAND = ("-m", "quadstep.bench", "--compile-probe")
"""How ``warm_start`` re-invokes the bench in a fresh process (the hidden sub-mode)."""


def _median(xs: list[float]) -> float:
    """The median of a list of numbers, as a Python float."""
    return float(np.median(np.asarray(xs)))


def machine() -> dict[str, Any]:
    """The machine the figures come from: date, CPU, cores, load, jax devices, XLA flags, and
    whether XLA's backend optimisations are off (``JAX_DISABLE_MOST_OPTIMIZATIONS``, as the
    test suite sets it: figures made so are not the trained program's)."""
    return {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cpu": devices.cpu_model(),
        "cores": devices.cpu_count(),
        "load_avg_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "jax_devices": [str(d) for d in jax.local_devices()],
        "platform": jax.default_backend(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "optimizations_disabled": bool(jax.config.values["jax_disable_most_optimizations"]),
        "python": platform.python_version(),
    }


def _mem_bytes(compiled: Any) -> dict[str, int]:
    """XLA's buffer assignment for one compiled call, in bytes: argument, output,
    temp, alias, and their peak (argument + output + temp - alias); {} if the
    backend does not report it."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # not every backend reports it
        return {}
    if ma is None:
        return {}
    out = {
        "argument_bytes": int(ma.argument_size_in_bytes),
        "output_bytes": int(ma.output_size_in_bytes),
        "temp_bytes": int(ma.temp_size_in_bytes),
        "alias_bytes": int(getattr(ma, "alias_size_in_bytes", 0)),
    }
    out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] + out["temp_bytes"] - out["alias_bytes"]
    return out


def _device_peak() -> int | None:
    """The first device's own peak of bytes in use (GPUs), or None where it keeps no count (CPU)."""
    stats = jax.local_devices()[0].memory_stats()
    return None if not stats else int(stats.get("peak_bytes_in_use", 0)) or None


class Generation:
    """The training step for one config and engine: compiled, its state, and a timed call.

    engine: "mjx" (the compiled MJX scan, sharded over n_devices) or "native"
    (``native_rollout``: mujoco.batch on every core, one JAX device for the GA).
    Attributes: n_devices (the batch is split over them), trace_s and compile_s
    (seconds to lower and to compile the step), memory (``_mem_bytes``), evolver.
    """

    def __init__(self, world: World, cfg: Config, n_devices: int | None, engine: str = "mjx"):

        batch, rep = evolve.shardings(engine, n_devices)
        self.n_devices = 1 if batch is None else batch.mesh.size
        episodes = cfg.ga.population * cfg.rollout.n_starts
        if episodes % self.n_devices:
            raise BenchError(
                f"population x starts = {episodes} does not split over {self.n_devices} devices; "
                f"use a multiple of {self.n_devices} or n_devices=1"
            )
        put = (lambda x: jax.device_put(x, rep)) if rep is not None else (lambda x: x)
        t0 = time.perf_counter()
        self.evolver = evolve.Evolver(world, cfg, 0, sharding=batch, replicated=rep, engine=engine)
        self.mx = self.evolver.model()
        self.state = put(self.evolver.init())
        self.total = np.int32(2**30)
        lowered = self.evolver.block.lower(self.mx, self.state, self.total)
        t1 = time.perf_counter()
        self.block = lowered.compile()
        t2 = time.perf_counter()
        self.trace_s, self.compile_s = t1 - t0, t2 - t1
        self.memory = _mem_bytes(self.block)

    def __call__(self) -> float:
        """Run one generation; its wall time, s."""
        t = time.perf_counter()
        self.state, m = self.block(self.mx, self.state, self.total)
        jax.block_until_ready((self.state, m))
        return time.perf_counter() - t


class Timed(NamedTuple):
    """Something to time: ``call()`` runs it once and returns extra figures (or {}).

    steps: env-steps per call.  info: figures known before timing (compile s, memory).
    """

    name: str
    call: Callable[[], dict]
    steps: int
    info: dict


def measure(items: list[Timed], repeats: int) -> list[dict[str, Any]]:
    """Warm each item up once, then time them round-robin ``repeats`` times (so
    that a change in the machine's load hits all alike); a row per item with
    the medians (s_per_generation, cpu_s_per_generation in s; env_steps_per_s,
    env_steps_per_cpu_s; walls_s, every timed call's wall s)."""
    for it in items:
        it.call()
    walls: dict[str, list[float]] = {it.name: [] for it in items}
    cpus: dict[str, list[float]] = {it.name: [] for it in items}
    extras: dict[str, list[dict]] = {it.name: [] for it in items}
    for _ in range(repeats):
        for it in items:
            t, c = time.perf_counter(), time.process_time()
            extra = it.call()
            walls[it.name].append(time.perf_counter() - t)
            cpus[it.name].append(time.process_time() - c)
            extras[it.name].append(extra)
    rows = []
    for it in items:
        s = _median(walls[it.name])
        row = {"engine": it.name, **it.info, "s_per_generation": s, "env_steps_per_s": it.steps / s}
        # CPU seconds of all this process's threads: less sensitive to other jobs on a shared machine
        cpu = _median(cpus[it.name])
        row.update(cpu_s_per_generation=cpu, env_steps_per_cpu_s=it.steps / cpu if cpu > 0 else None)
        row["walls_s"] = walls[it.name]
        for key in extras[it.name][0]:
            row[key] = _median([e[key] for e in extras[it.name]])
        rows.append(row)
    return rows


def prepare_generation(world: World, cfg: Config, n_devices: int | None, engine: str = "mjx") -> Timed:
    """The training step of an engine (one generation per call: ask, the episodes, tell),
    compiled; info has its devices, trace and compile s and memory bytes.  The native
    engine's calls also report their split, s: physics_s (``Batch.step``, the controller in
    MuJoCo's threads inside it), host_s (the rest of the episodes' call)."""
    gen = Generation(world, cfg, n_devices, engine)
    native = gen.evolver.native
    if native:  # every episode to its end, as MJX steps them: env-steps/s counts simulated steps
        native.freeze = False

    def call():
        gen()
        return {f"{k}_s": v for k, v in native.timing.items()} if native else {}

    info = {"devices": gen.n_devices, "trace_s": gen.trace_s, "compile_s": gen.compile_s, **gen.memory}
    if native:
        info["threads"] = native.batch.nthread
    peak = _device_peak()
    if peak and engine == "mjx":
        info["device_peak_bytes"] = peak
    return Timed(engine, call, rollout.env_steps_per_generation(cfg), info)


def _starts(world: World, cfg: Config) -> Any:
    """One start per episode of a generation (population x starts, genome-major), as a
    generation lays them out: fields (P*K, ...)."""
    p, k = cfg.ga.population, cfg.rollout.n_starts
    genomes = ann.sample(cfg.ann, jax.random.key(0), p)
    return rollout.pair_up(genomes, rollout.sample_starts(world, cfg, jax.random.key(1), k))[1]


def prepare_physics(world: World, cfg: Config, n_devices: int | None, nthread: int) -> list[Timed]:
    """Physics alone, constant servo targets: MJX (vmapped scan of mjx.step) and
    native (Batch.step, a call per step and one call per episode)."""
    starts = _starts(world, cfg)
    n, steps = int(starts.qpos.shape[0]), rollout.n_steps(cfg)
    batch, rep = devices.batch_shardings(n_devices)
    mx = _mjx.put_model(world.model)
    template = _mjx.make_data(mx)

    def one(mx, qpos):
        def body(d, _):
            return mjx.step(mx, d), None

        return jax.lax.scan(body, template.replace(qpos=qpos), None, length=steps)[0].qpos

    qpos = starts.qpos.astype(template.qpos.dtype)
    if batch is not None:
        qpos, mx = jax.device_put(qpos, batch), jax.device_put(mx, rep)
    t = time.perf_counter()
    compiled = jax.jit(jax.vmap(one, in_axes=(None, 0))).lower(mx, qpos).compile()
    compile_s = time.perf_counter() - t

    def call_mjx():
        jax.block_until_ready(compiled(mx, qpos))
        return {}

    b = mujoco.batch.Batch(world.model, n, nthread=nthread)
    q = b.bind("qpos")
    q0 = np.asarray(starts.qpos, np.float64)

    def call_native():  # a call per step, as in the closed loop
        b.reset()
        q[:] = q0
        for _ in range(steps):
            b.step()
        return {}

    def call_native_nstep():  # the whole episode in one call: the C engine's ceiling
        b.reset()
        q[:] = q0
        b.step(nstep=steps)
        return {}

    return [
        Timed("mjx physics only", call_mjx, n * steps, {"compile_s": compile_s}),
        Timed("native physics only", call_native, n * steps, {"threads": b.nthread}),
        Timed("native physics only, one call", call_native_nstep, n * steps, {"threads": b.nthread}),
    ]


def warm_start(cfg_dict: dict, cache_dir: str, n_devices: int, engine: str = "mjx") -> dict[str, Any]:
    """Time a fresh process that compiles the same training step from the persistent cache.

    Returns the probe's figures (``compile_probe``, s) plus process_wall_s, or
    {"error": its last line of stderr}.
    """
    cmd = [
        sys.executable, *PROBE_COMMAND, "--cache-dir", cache_dir, "--devices", str(n_devices),
        "--engine", engine,
    ]  # fmt: skip
    t = time.perf_counter()
    r = subprocess.run(
        cmd, input=json.dumps(cfg_dict), capture_output=True, text=True, timeout=600, check=False
    )
    wall = time.perf_counter() - t
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "failed"}
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    return out


def compile_probe(
    source: TextIO, cache_dir: str | None, n_devices: int | None, engine: str = "mjx", t0: float | None = None
) -> dict[str, float]:
    """The warm-start probe's work: read a config as JSON from ``source``, compile its
    training step for ``engine`` (native: also build its batch).

    t0: ``time.perf_counter()`` before the heavy imports (the command's, before it imported
    this module), so a fresh process's import cost is in import_s.  Returns import_s,
    trace_s, compile_s and total_s (s); total_s ends when the compiled step is ready to run
    its first generation.
    """
    t0 = time.perf_counter() if t0 is None else t0
    devices.enable_compilation_cache(cache_dir)
    cfg = config_mod.from_dict(json.loads(source.read()))
    world = world_mod.load(cfg.world)
    t1 = time.perf_counter()
    gen = Generation(world, cfg, n_devices, engine)
    return {
        "import_s": t1 - t0,
        "trace_s": gen.trace_s,
        "compile_s": gen.compile_s,
        "total_s": time.perf_counter() - t0,
    }
