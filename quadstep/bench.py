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
    from quadstep import config as config_mod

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
    import numpy as np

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
        import numpy as np

        from quadstep import evolve
        from quadstep._mjx import mjx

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


def time_mjx(world, cfg, repeats: int, n_devices: int | None) -> dict:
    from quadstep import rollout

    gen = MJXGeneration(world, cfg, n_devices)
    gen()  # warm-up
    walls = [gen() for _ in range(repeats)]
    s = _median(walls)
    steps = cfg.ga.population * cfg.rollout.n_starts * rollout.n_steps(cfg)
    row = {
        "engine": "mjx",
        "devices": gen.n_devices,
        "s_per_generation": s,
        "env_steps_per_s": steps / s,
        "trace_s": gen.trace_s,
        "compile_s": gen.compile_s,
        **gen.memory,
    }
    peak = _device_peak()
    if peak:
        row["device_peak_bytes"] = peak
    return row


def time_native(world, cfg, repeats: int, nthread: int) -> dict:
    import jax

    from quadstep import ann, native, rollout

    p, k = cfg.ga.population, cfg.rollout.n_starts
    genomes = ann.sample(cfg.ann, jax.random.key(0), p)
    starts = rollout.sample_starts(world, cfg, jax.random.key(1), k)
    flat_g = jax.numpy.repeat(genomes, k, axis=0)
    flat_s = jax.tree.map(lambda x: jax.numpy.tile(x, (p,) + (1,) * (x.ndim - 1)), starts)
    t0 = time.perf_counter()
    nat = native.Native(world, cfg, p * k, nthread=nthread)
    nat.run(flat_g, flat_s)  # warm-up, compiles the controller step
    warm = time.perf_counter() - t0
    walls, parts = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        nat.run(flat_g, flat_s)
        walls.append(time.perf_counter() - t)
        parts.append(dict(nat.timing))
    s = _median(walls)
    steps = p * k * rollout.n_steps(cfg)
    row = {
        "engine": "native",
        "threads": nat.batch.nthread,
        "s_per_generation": s,
        "env_steps_per_s": steps / s,
        "first_call_s": warm,
    }
    for key in parts[0]:
        row[f"{key}_s"] = _median([q[key] for q in parts])
    return row


def profile_physics(world, cfg, repeats: int, n_devices: int | None, nthread: int) -> list[dict]:
    """Physics alone, constant servo targets: MJX (vmapped scan of mjx.step) and native (Batch.step)."""
    import jax
    import jax.numpy as jnp
    import mujoco.batch
    import numpy as np

    from quadstep import rollout
    from quadstep._mjx import mjx

    n = cfg.ga.population * cfg.rollout.n_starts
    steps = rollout.n_steps(cfg)
    starts = rollout.sample_starts(world, cfg, jax.random.key(1), n)
    rows = []

    batch, rep = devices.batch_shardings(n_devices)
    mx = mjx.put_model(world.model)
    template = mjx.make_data(mx)

    def one(mx, qpos):
        def body(d, _):
            return mjx.step(mx, d), None

        return jax.lax.scan(body, template.replace(qpos=qpos), None, length=steps)[0].qpos

    f = jax.jit(jax.vmap(one, in_axes=(None, 0)))
    qpos = starts.qpos.astype(template.qpos.dtype)
    if batch is not None:
        qpos, mx = jax.device_put(qpos, batch), jax.device_put(mx, rep)
    t = time.perf_counter()
    compiled = f.lower(mx, qpos).compile()
    compile_s = time.perf_counter() - t

    def call():
        t = time.perf_counter()
        jax.block_until_ready(compiled(mx, qpos))
        return time.perf_counter() - t

    call()
    s = _median([call() for _ in range(repeats)])
    rows.append(
        {"engine": "mjx physics only", "s_per_generation": s, "env_steps_per_s": n * steps / s}
        | {"compile_s": compile_s}
    )

    b = mujoco.batch.Batch(world.model, n, nthread=nthread)
    q = b.bind("qpos")
    q0 = np.asarray(starts.qpos, np.float64)

    def call_native():
        b.reset()
        q[:] = q0
        t = time.perf_counter()
        for _ in range(steps):
            b.step()
        return time.perf_counter() - t

    call_native()
    s = _median([call_native() for _ in range(repeats)])
    rows.append({"engine": "native physics only", "s_per_generation": s, "env_steps_per_s": n * steps / s})
    del jnp
    return rows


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
    from quadstep import config as config_mod
    from quadstep import runner
    from quadstep import world as world_mod

    runner.enable_compilation_cache(args.cache_dir)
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
    if "compile_s" in r:
        parts.append(f"compile {r['compile_s']:6.1f} s")
    if "peak_bytes" in r:
        parts.append(f"mem {_fmt_bytes(r['peak_bytes'])}")
    return "  ".join(parts)


def run(args, log=print) -> dict:
    import jax

    from quadstep import config as config_mod
    from quadstep import rollout, runner
    from quadstep import world as world_mod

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
        f"generation: population {p} x {k} starts x {t} steps (dt {w.timestep} s, solver iterations "
        f"{w.iterations}, line search {w.ls_iterations}, joint limits {'on' if w.joint_limits else 'off'}); "
        f"median of {repeats} after a warm-up\n"
    )

    mj = time_mjx(world, cfg, repeats, n_dev)
    log(_row_line(f"MJX, {mj['devices']} device(s)", mj))
    probe = warm_start(config_mod.to_dict(cfg), cache_dir, mj["devices"])
    mj["warm_start"] = probe
    if "error" in probe:
        log(f"  warm start: failed ({probe['error']})")
    else:
        log(
            f"  compile: cold {mj['compile_s']:.1f} s (trace {mj['trace_s']:.1f} s); warm, in a fresh process: "
            f"compile {probe['compile_s']:.1f} s, import+trace+compile {probe['total_s']:.1f} s "
            f"(process {probe['process_wall_s']:.1f} s)"
        )
    rows = [mj]
    if not args.no_native:
        nt = time_native(world, cfg, repeats, nthread)
        log(_row_line(f"native MuJoCo, {nt['threads']} threads", nt))
        log(
            f"  native split: controller call {nt['controller_s']:.2f} s, physics {nt['physics_s']:.2f} s, "
            f"host copies {nt['host_s']:.2f} s"
        )
        rows.append(nt)
        res["mjx_over_native"] = mj["env_steps_per_s"] / nt["env_steps_per_s"]
        log(f"MJX / native throughput: {res['mjx_over_native']:.2f}x")
    if not args.no_profile:
        prof = profile_physics(world, cfg, repeats, n_dev, nthread)
        for r in prof:
            log(_row_line(r["engine"], r))
        rows.extend(prof)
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
    mj = time_mjx(world, cfg, repeats, n_dev)
    mj[key] = value
    out = [mj]
    line = _row_line(f"  {key} {value:g}: MJX", mj)
    if not args.no_native:
        nt = time_native(world, cfg, repeats, nthread)
        nt[key] = value
        out.append(nt)
        line += f"  | native {nt['env_steps_per_s'] / 1e3:7.1f}k  MJX/native {mj['env_steps_per_s'] / nt['env_steps_per_s']:.2f}x"
    log(line)
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.compile_probe:
        return compile_probe(args)
    from quadstep.config import ConfigError
    from quadstep.world import WorldError

    try:
        res = run(args)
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
