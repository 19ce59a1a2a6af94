"""``python -m quadstep.bench``: how fast a generation is, MJX beside native MuJoCo, in one run.

A generation is population x starts episodes of the full loop: sensors -> ANN
-> CPG -> servo targets -> physics -> eq 9 and the episode rules.  The bench
times, each as the median of ``--repeats`` calls after one warm-up call:

* **MJX**: the training step itself (``evolve.Evolver.block``, one generation
  per call: ask, evaluate, tell), sharded over every local device.  Also its
  compile time, cold (an empty persistent cache) and warm (a fresh process that
  finds the cache: import, trace, load), and the memory XLA's buffer
  assignment gives the compiled generation (arguments + outputs + temporaries:
  on CPU this is the peak the generation allocates; on a GPU also the device's
  own peak counter).
* **native**: ``quadstep.native.Native``: the same MJCF and settings on native
  MuJoCo (float64, ``mujoco.batch.Batch`` on every core), closed loop from
  Python with the same jitted controller and episode rules, one batch call per
  control step.  What a CPU user would write instead.  Its time is split into
  the controller call, the physics call and the host's copies.
* **profile**: the physics alone (no controller, constant targets) in both
  engines, to show where each one's time goes.
* **scaling**: rows over population (short episodes) and over episode length
  (memory must not grow with it).

env-steps/s counts every episode's every step (population x starts x steps /
seconds): both engines run all of them.  Nothing here is asserted; the figures
are printed, and written as JSON with ``--json FILE``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from quadstep import devices

DEFAULT_SCALING_POPULATIONS = (64, 256, 1024, 4096)
DEFAULT_SCALING_SECONDS = (0.5, 2.0, 8.0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m quadstep.bench",
        description="Time generation evaluation with MJX and with native MuJoCo side by side.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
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
        "--cache-dir",
        default=None,
        help="persistent compilation cache (default: a fresh temporary one, so that 'cold' is cold)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, as for quadstep.train (e.g. world.iterations=2)",
    )
    p.add_argument("--quick", action="store_true", help="a small smoke run: population 32, 1 s, 2 repeats")
    p.add_argument("--json", dest="json_path", default=None, metavar="FILE", help="also write the results")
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
    p.add_argument("--compile-probe", action="store_true", help=argparse.SUPPRESS)
    return p


class BenchError(ValueError):
    """Bad bench arguments; the message says what to pass."""


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise BenchError(f"{what}={text!r}: expected comma-separated numbers, e.g. 64,256") from None


def resolve(args):
    """(config, scaling populations, scaling seconds) from the arguments."""
    from quadstep.core import config as config_mod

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


def _median(xs):
    return float(np.median(np.asarray(xs)))


def machine() -> dict:
    import jax

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cpu": cpu,
        "cores": devices.cpu_count(),
        "load_avg_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "jax_devices": [str(d) for d in jax.local_devices()],
        "platform": jax.default_backend(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "python": platform.python_version(),
    }


def _mem_bytes(compiled) -> dict:
    """XLA's buffer assignment for one compiled call: argument, output, temp bytes."""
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
    import jax

    stats = jax.local_devices()[0].memory_stats()
    return None if not stats else int(stats.get("peak_bytes_in_use", 0)) or None


class MJXGeneration:
    """The training step for one config: compiled, its state, and a timed call."""

    def __init__(self, world, cfg, n_devices: int | None):
        import jax

        from quadstep._mjx import mjx
        from quadstep.core import evolve

        batch, rep = devices.batch_shardings(n_devices)
        self.n_devices = 1 if batch is None else batch.mesh.size
        episodes = cfg.ga.population * cfg.rollout.n_starts
        if episodes % self.n_devices:
            raise BenchError(
                f"population x starts = {episodes} does not split over {self.n_devices} devices; "
                f"use a multiple of {self.n_devices} or --devices 1"
            )
        put = (lambda x: jax.device_put(x, rep)) if rep is not None else (lambda x: x)
        t0 = time.perf_counter()
        self.mx = put(mjx.put_model(world.model))
        self.evolver = evolve.Evolver(world, cfg, 0, sharding=batch, replicated=rep)
        self.state = put(self.evolver.init())
        self.total = np.int32(2**30)
        lowered = self.evolver.block.lower(self.mx, self.state, self.total)
        t1 = time.perf_counter()
        self.block = lowered.compile()
        t2 = time.perf_counter()
        self.trace_s, self.compile_s = t1 - t0, t2 - t1
        self.memory = _mem_bytes(self.block)

    def __call__(self) -> float:
        import jax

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


def measure(items: list[Timed], repeats: int) -> list[dict]:
    """Warm each item up once, then time them round-robin ``repeats`` times (so
    that a change in the machine's load hits all alike); a row per item with
    the medians."""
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


def prepare_mjx(world, cfg, n_devices: int | None) -> Timed:
    import jax

    from quadstep.core import rollout

    gen = MJXGeneration(world, cfg, n_devices)

    def call():
        gen()
        return {}

    info = {"devices": gen.n_devices, "trace_s": gen.trace_s, "compile_s": gen.compile_s, **gen.memory}
    peak = _device_peak()
    if peak:
        info["device_peak_bytes"] = peak
    del jax
    steps = cfg.ga.population * cfg.rollout.n_starts * rollout.n_steps(cfg)
    return Timed("mjx", call, steps, info)


def _population(world, cfg):
    """One genome and one start per episode (population x starts), as make_evaluate lays them out."""
    import jax
    import jax.numpy as jnp

    from quadstep.core import ann, rollout

    p, k = cfg.ga.population, cfg.rollout.n_starts
    genomes = ann.sample(cfg.ann, jax.random.key(0), p)
    starts = rollout.sample_starts(world, cfg, jax.random.key(1), k)
    flat_g = jnp.repeat(genomes, k, axis=0)
    flat_s = jax.tree.map(lambda x: jnp.tile(x, (p,) + (1,) * (x.ndim - 1)), starts)
    return flat_g, flat_s


def prepare_native(world, cfg, nthread: int) -> Timed:
    from quadstep.core import native, rollout

    flat_g, flat_s = _population(world, cfg)
    nat = native.Native(world, cfg, len(flat_g), nthread=nthread)

    def call():
        nat.run(flat_g, flat_s)
        return {f"{k}_s": v for k, v in nat.timing.items()}

    steps = len(flat_g) * rollout.n_steps(cfg)
    return Timed("native", call, steps, {"threads": nat.batch.nthread})


def prepare_physics(world, cfg, n_devices: int | None, nthread: int) -> list[Timed]:
    """Physics alone, constant servo targets: MJX (vmapped scan of mjx.step) and native (Batch.step)."""
    import jax
    import mujoco.batch

    from quadstep._mjx import mjx
    from quadstep.core import rollout

    _, starts = _population(world, cfg)
    n, steps = int(starts.qpos.shape[0]), rollout.n_steps(cfg)
    batch, rep = devices.batch_shardings(n_devices)
    mx = mjx.put_model(world.model)
    template = mjx.make_data(mx)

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


def warm_start(cfg_dict: dict, cache_dir: str, n_devices: int) -> dict:
    """Time a fresh process that compiles the same training step from the persistent cache."""
    cmd = [
        sys.executable,
        "-m",
        "quadstep.bench",
        "--compile-probe",
        "--cache-dir",
        cache_dir,
        "--devices",
        str(n_devices),
    ]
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


def compile_probe(args) -> int:
    """--compile-probe: read a config as JSON on stdin, compile its training step, print timings."""
    t0 = time.perf_counter()
    from quadstep.core import config as config_mod
    from quadstep.core import world as world_mod
    from quadstep.runs import runner

    devices.enable_compilation_cache(args.cache_dir)
    cfg = config_mod.from_dict(json.loads(sys.stdin.read()))
    world = world_mod.load(cfg.world)
    t1 = time.perf_counter()
    gen = MJXGeneration(world, cfg, args.devices or None)
    print(
        json.dumps(
            {
                "import_s": t1 - t0,
                "trace_s": gen.trace_s,
                "compile_s": gen.compile_s,
                "total_s": time.perf_counter() - t0,
            }
        )
    )
    return 0


TUNING = (
    ("as configured", ()),
    ("no joint limits", ("world.joint_limits=false",)),
    ("line search 1", ("world.ls_iterations=1",)),
    ("4 contact slots", ("world.max_contacts=4",)),
    ("CG solver", ("world.solver=cg",)),
    (
        "no limits, ls 1, 4 slots",
        ("world.joint_limits=false", "world.ls_iterations=1", "world.max_contacts=4"),
    ),
    (
        "no limits, ls 1, 4 slots, CG",
        ("world.joint_limits=false", "world.ls_iterations=1", "world.max_contacts=4", "world.solver=cg"),
    ),
    ("converged solver (4 / 8)", ("world.iterations=4", "world.ls_iterations=8")),
    ("timestep 0.02 s", ("world.timestep=0.02",)),
)
"""The settings ``--tuning`` compares, each applied on top of the configured one."""


def _penetration(world, traj) -> np.ndarray:
    """Deepest foot penetration (m) into the floor or the step's top per episode, while active.

    From the recorded foot centres: the surface under a foot is the step's top
    over the platform and the floor elsewhere.  Feet within two radii of the
    step's front edge are left out: there a foot meets the face or the corner,
    not the surface below it.  traj fields (K, T, ...)."""
    w = world.cfg
    r = float(world.model.geom_size[world.foot_geoms[0], 0])
    x, y, z = (traj.foot_pos[..., i] for i in range(3))
    inside = (np.abs(y) <= w.step_width / 2) & (x <= w.step_x + w.step_depth)
    on_step = inside & (x >= w.step_x)
    near_edge = inside & (np.abs(x - w.step_x) < 2 * r)
    surface = np.where(on_step, world.step_height, 0.0)
    pen = np.maximum(0.0, surface + r - z) * (traj.active[..., None] & ~near_edge)
    return pen.max(axis=(1, 2))


def _overshoot_deg(world, traj) -> np.ndarray:
    """Largest excursion of a joint past its range (deg) per episode, while active."""
    m = world.model
    hinge = m.jnt_type == 3  # mjJNT_HINGE, in qpos order after the free joint
    lo, hi = m.jnt_range[hinge].T
    q = traj.qpos_joints
    past = np.maximum(q - hi, lo - q) * traj.active[..., None]
    return np.degrees(np.maximum(past, 0.0).max(axis=(1, 2)))


def _solver_error(world, traj, steps: int) -> float:
    """Torso error (m) of the engine's physics against a converged native solve.

    The recorded servo targets are replayed open loop in native MuJoCo with 50
    solver and 50 line-search iterations at the same timestep, from the same
    starts; the error is the median over episodes of the largest torso
    distance over the first ``steps`` steps."""
    import mujoco
    import mujoco.batch

    m = _copy_model(world.model)
    m.opt.iterations, m.opt.ls_iterations = 50, 50
    k = traj.qpos.shape[0]
    b = mujoco.batch.Batch(m, k, nthread=0)
    b.bind("qpos")[:] = traj.qpos[:, 0]
    ctrl = np.asarray(traj.ctrl[:, :steps], np.float64)
    out = b.rollout(steps, control=ctrl, control_spec=int(mujoco.mjtState.mjSTATE_CTRL), record=("qpos",))
    ref = out["qpos"][:, :, :3]  # state after each step: traj.qpos[:, 1:]
    got = traj.qpos[:, 1 : steps + 1, :3]
    n = min(ref.shape[1], got.shape[1])
    return float(np.median(np.linalg.norm(ref[:, :n] - got[:, :n], axis=-1).max(axis=1)))


def _copy_model(model):
    import copy

    return copy.deepcopy(model)


def _energy_drift(world, seconds: float = 2.0) -> float:
    """Relative change of total energy in passive free flight (native, no actuation,
    damping, gravity or constraints, a random spin): the integrator's drift at this timestep."""
    import mujoco

    m = _copy_model(world.model)
    m.dof_damping[:] = 0.0
    # no constraints (joint limits would dissipate), no actuation, no gravity: energy must stay
    off = mujoco.mjtDisableBit
    m.opt.disableflags |= int(off.mjDSBL_ACTUATION) | int(off.mjDSBL_CONSTRAINT) | int(off.mjDSBL_GRAVITY)
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    m.opt.gravity[:] = 0.0
    d = mujoco.MjData(m)
    d.qpos[2] = 5.0
    rng = np.random.default_rng(0)
    d.qvel[:] = rng.uniform(-1, 1, m.nv) * 2.0
    mujoco.mj_forward(m, d)
    e0 = float(d.energy.sum())
    for _ in range(round(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    return abs(float(d.energy.sum()) - e0) / abs(e0)


def tuning(args, log=print) -> dict:
    """``--tuning``: every setting of ``TUNING``: speed (MJX and native, side by side) and quality."""
    import jax

    from quadstep.core import analysis, native, rollout, success
    from quadstep.core import config as config_mod
    from quadstep.core import world as world_mod

    base, _, _ = resolve(args)
    genome, source = _genome(args, base)
    n_dev = args.devices or None
    nthread = args.nthread or devices.cpu_count()
    k = args.tuning_starts
    pick = [int(x) for x in _floats(args.tuning_settings, "--tuning-settings")] or range(len(TUNING))
    if any(not 0 <= i < len(TUNING) for i in pick):
        raise BenchError(f"--tuning-settings={args.tuning_settings}: indices go from 0 to {len(TUNING) - 1}")
    settings = [TUNING[i] for i in pick]
    log(f"tuning: {len(settings)} settings; quality from {k} held-out starts of {source}\n")
    items, quality = [], []
    for label, ov in settings:
        cfg = config_mod.override(base, list(ov))
        world = world_mod.load(cfg.world)
        items.append(prepare_mjx(world, cfg, n_dev)._replace(name=f"mjx|{label}"))
        items.append(prepare_native(world, cfg, nthread)._replace(name=f"native|{label}"))
        qcfg = config_mod.replace(cfg, {"rollout.episode_seconds": args.tuning_episode})
        starts = rollout.sample_starts(world, qcfg, jax.random.key(12345), k)
        ev_m = analysis.Analyser(world, qcfg, n=k).evaluate(genome, starts)
        ev_n = native.evaluate(world, qcfg, genome, starts, nthread=nthread, record=True)
        t = ev_m.trajectory
        q = {
            "setting": label,
            "overrides": list(ov),
            "penetration_mm": 1e3 * float(np.median(_penetration(world, t))),
            "native_penetration_mm": 1e3 * float(np.median(_penetration(world, ev_n.trajectory))),
            "overshoot_deg": float(np.max(_overshoot_deg(world, t))),
            "solver_error_mm": 1e3 * _solver_error(world, t, min(100, t.qpos.shape[1] - 1)),
            "energy_drift": _energy_drift(world),
            "mjx_unstable": int(ev_m.summary.unstable.sum()),
            "mjx_fitness": float(ev_m.summary.fitness.mean()),
            "native_fitness": float(ev_n.summary.fitness.mean()),
            "mjx_success": float(success.episode_success(ev_m.summary).mean()),
            "native_success": float(success.episode_success(ev_n.summary).mean()),
            "native_unstable": int(ev_n.summary.unstable.sum()),
        }
        quality.append(q)
        log(f"  prepared {label}")
    # the gait in reference physics: native MuJoCo, the MJCF as designed, a converged solver
    ref_cfg = config_mod.override(
        base,
        [
            "world.iterations=50",
            "world.ls_iterations=50",
            "world.joint_limits=true",
            "world.max_contacts=0",
            "world.solver=newton",
            f"rollout.episode_seconds={args.tuning_episode}",
        ],
    )
    ref_world = world_mod.load(ref_cfg.world)
    ref_starts = rollout.sample_starts(ref_world, ref_cfg, jax.random.key(12345), k)
    ev_r = native.evaluate(ref_world, ref_cfg, genome, ref_starts, nthread=nthread)
    reference = {
        "fitness": float(ev_r.summary.fitness.mean()),
        "success": float(success.episode_success(ev_r.summary).mean()),
        "unstable": int(ev_r.summary.unstable.sum()),
    }
    rows = measure(items, args.repeats)
    by = {r["engine"]: r for r in rows}
    head = (
        f"{'setting':<42} {'MJX k/s':>8} {'native':>7} {'ratio':>6} {'pen mm mjx/nat':>15} {'past range':>10} "
        f"{'solver err':>10} {'E drift':>8} {'E mjx/nat':>11} {'success mjx/nat':>15}"
    )
    log("\n" + head)
    for q in quality:
        mj, nt = by[f"mjx|{q['setting']}"], by[f"native|{q['setting']}"]
        q.update(
            mjx_env_steps_per_s=mj["env_steps_per_s"],
            native_env_steps_per_s=nt["env_steps_per_s"],
            mjx_env_steps_per_cpu_s=mj["env_steps_per_cpu_s"],
            native_env_steps_per_cpu_s=nt["env_steps_per_cpu_s"],
            mjx_over_native=mj["env_steps_per_s"] / nt["env_steps_per_s"],
            mjx_compile_s=mj["compile_s"],
        )
        pen = f"{q['penetration_mm']:.1f}/{q['native_penetration_mm']:.1f}"
        fit = f"{q['mjx_fitness']:.0f}/{q['native_fitness']:.0f}"
        ok = f"{q['mjx_success']:.2f}/{q['native_success']:.2f}"
        log(
            f"{q['setting']:<42} {mj['env_steps_per_s'] / 1e3:8.1f} {nt['env_steps_per_s'] / 1e3:7.1f} "
            f"{q['mjx_over_native']:6.2f} {pen:>15} {q['overshoot_deg']:6.2f} deg "
            f"{q['solver_error_mm']:7.1f} mm {q['energy_drift']:8.1e} {fit:>11} {ok:>15}"
        )
    log(
        f"reference (native, the MJCF as designed, 50 / 50 solver iterations): E {reference['fitness']:.0f}, "
        f"success {reference['success']:.2f}, unstable {reference['unstable']}"
    )
    return {"tuning": quality, "tuning_rows": rows, "reference": reference, "genome": source}


def _genome(args, cfg):
    """(genome, description): --genome FILE (a run's best.npz) or the prior mean."""
    from quadstep.core import ann

    if not args.genome:
        return np.asarray(
            ann.prior_mean(cfg.ann)
        ), "the prior-mean genome (pass --genome RUN/best.npz for an evolved gait)"
    try:
        with np.load(args.genome, allow_pickle=False) as z:
            g = np.asarray(z["genome"], np.float32)
    except (OSError, KeyError, ValueError) as e:
        raise BenchError(
            f"--genome {args.genome}: cannot read a genome from it ({e}); pass a run's best.npz"
        ) from None
    if g.shape != (cfg.ann.n_genes,):
        raise BenchError(
            f"--genome {args.genome} has {g.shape} genes; this config needs ({cfg.ann.n_genes},)"
        )
    return g, f"the genome in {args.genome}"


def _fmt_bytes(n) -> str:
    if n is None:
        return "-"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _row_line(label: str, r: dict) -> str:
    parts = [
        f"{label:<34}",
        f"{r['env_steps_per_s'] / 1e3:9.1f}k steps/s",
        f"{r['s_per_generation']:8.3f} s/gen",
    ]
    if r.get("env_steps_per_cpu_s"):
        parts.append(f"{r['env_steps_per_cpu_s'] / 1e3:7.1f}k steps/cpu-s")
    if "compile_s" in r:
        parts.append(f"compile {r['compile_s']:6.1f} s")
    if "peak_bytes" in r:
        parts.append(f"mem {_fmt_bytes(r['peak_bytes'])}")
    return "  ".join(parts)


def run(args, log=print) -> dict:
    import jax

    from quadstep.core import config as config_mod
    from quadstep.core import rollout
    from quadstep.core import world as world_mod
    from quadstep.runs import runner

    cfg, pops, secs = resolve(args)
    tmp = None
    cache_dir = args.cache_dir
    if cache_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="quadstep-bench-cache-")
        cache_dir = tmp.name
    runner.enable_compilation_cache(cache_dir)
    world = world_mod.load(cfg.world)
    n_dev = args.devices or None
    nthread = args.nthread or devices.cpu_count()
    repeats = 2 if args.quick and args.repeats == 3 else args.repeats
    res = {"machine": machine(), "config": config_mod.to_dict(cfg), "cache_dir": cache_dir}
    m = res["machine"]
    log(
        f"quadstep bench  {m['date']}  {m['cpu']}, {m['cores']} cores, load {m['load_avg_1_5_15']}, "
        f"jax {jax.__version__} on {len(m['jax_devices'])} {m['platform']} device(s)"
    )
    p, k, t = cfg.ga.population, cfg.rollout.n_starts, rollout.n_steps(cfg)
    w = cfg.world
    log(
        f"generation: population {p} x {k} starts x {t} steps (dt {w.timestep} s, {w.solver} solver, "
        f"{w.iterations} iteration(s), line search {w.ls_iterations}, joint limits "
        f"{'on' if w.joint_limits else 'off'}, contact slots {w.max_contacts or 'one per pair'}); "
        f"median of {repeats} after a warm-up\n"
    )

    items = [prepare_mjx(world, cfg, n_dev)]
    if not args.no_native:
        items.append(prepare_native(world, cfg, nthread))
    if not args.no_profile:
        items.extend(prepare_physics(world, cfg, n_dev, nthread))
    rows = measure(items, repeats)
    by = {r["engine"]: r for r in rows}
    mj = by["mjx"]
    log(_row_line(f"MJX, {mj['devices']} device(s)", mj))
    probe = warm_start(config_mod.to_dict(cfg), cache_dir, mj["devices"])
    mj["warm_start"] = probe
    if "error" in probe:
        log(f"  warm start: failed ({probe['error']})")
    else:
        log(
            f"  compile: cold {mj['compile_s']:.1f} s (+ trace {mj['trace_s']:.1f} s); warm, in a fresh "
            f"process: compile {probe['compile_s']:.1f} s (+ trace {probe['trace_s']:.1f} s, imports "
            f"{probe['import_s']:.1f} s; process {probe['process_wall_s']:.1f} s)"
        )
    if "native" in by:
        nt = by["native"]
        log(_row_line(f"native MuJoCo, {nt['threads']} threads", nt))
        log(
            f"  native split: controller call {nt['controller_s']:.2f} s, physics {nt['physics_s']:.2f} s, "
            f"host copies {nt['host_s']:.2f} s"
        )
        res["mjx_over_native"] = mj["env_steps_per_s"] / nt["env_steps_per_s"]
        res["mjx_over_native_cpu"] = mj["env_steps_per_cpu_s"] / nt["env_steps_per_cpu_s"]
    for r in rows:
        if "physics only" in r["engine"]:
            log(_row_line(r["engine"], r))
    if "native" in by:
        log(
            f"MJX / native throughput: {res['mjx_over_native']:.2f}x "
            f"(per CPU-second: {res['mjx_over_native_cpu']:.2f}x)"
        )
    res["main"] = rows

    scaling = []
    if pops:
        log(f"\nscaling over population ({k} starts, {args.scaling_episode} s episodes):")
    for pop in pops:
        c = config_mod.replace(
            cfg,
            {
                "ga.population": pop,
                "rollout.episode_seconds": args.scaling_episode,
                "ga.elites": min(cfg.ga.elites, pop // 4),
            },
        )
        scaling.extend(_scaling_row(world, c, "population", pop, repeats, n_dev, nthread, args, log))
    if secs:
        log(f"\nscaling over episode length (population {p} x {k} starts):")
    for s in secs:
        c = config_mod.replace(cfg, {"rollout.episode_seconds": s})
        scaling.extend(_scaling_row(world, c, "episode_s", s, repeats, n_dev, nthread, args, log))
    res["scaling"] = scaling
    res["machine"]["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    if tmp is not None:
        tmp.cleanup()
    return res


def _scaling_row(world, cfg, key, value, repeats, n_dev, nthread, args, log) -> list[dict]:
    items = [prepare_mjx(world, cfg, n_dev)]
    if not args.no_native:
        items.append(prepare_native(world, cfg, nthread))
    rows = measure(items, repeats)
    for r in rows:
        r[key] = value
    mj = rows[0]
    line = _row_line(f"  {key} {value:g}: MJX", mj)
    if len(rows) > 1:
        nt = rows[1]
        ratio = mj["env_steps_per_s"] / nt["env_steps_per_s"]
        line += f"  | native {nt['env_steps_per_s'] / 1e3:7.1f}k  MJX/native {ratio:.2f}x"
    log(line)
    return rows


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.compile_probe:
        return compile_probe(args)
    from quadstep.core.config import ConfigError
    from quadstep.core.world import WorldError

    try:
        res = tuning(args) if args.tuning else run(args)
    except (BenchError, ConfigError, WorldError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json_path:
        with open(args.json_path, "w") as fh:
            json.dump(res, fh, indent=2)
            fh.write("\n")
        print(f"\nwrote {args.json_path}")
    return 0


if __name__ == "__main__":
    devices.configure_host_devices()
    sys.exit(main())
