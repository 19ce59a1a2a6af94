"""The bench's printed lines and its JSON document.

Each function formats figures already measured (``timing.measure``'s rows,
``timing.machine``'s facts, the warm-start probe's figures); none measures.
Speeds print in thousands of env-steps per second, times in seconds, memory
in binary units (KiB, MiB, GiB).
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from quadstep.config import Config


def fmt_bytes(n: float | None) -> str:
    """A byte count as B, KiB, MiB or GiB ('-' for None)."""
    if n is None:
        return "-"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def row_line(label: str, r: dict[str, Any]) -> str:
    """One timed row: env-steps/s, s per generation, per CPU-second, compile s, memory."""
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
        parts.append(f"mem {fmt_bytes(r['peak_bytes'])}")
    return "  ".join(parts)


def machine_line(m: dict[str, Any], jax_version: str) -> str:
    """The first line: date, CPU, cores, load and the jax devices (and a warning when XLA's
    optimisations were off)."""
    return (
        f"quadstep bench  {m['date']}  {m['cpu']}, {m['cores']} cores, load {m['load_avg_1_5_15']}, "
        f"jax {jax_version} on {len(m['jax_devices'])} {m['platform']} device(s)"
        + (
            "  [XLA optimisations OFF (JAX_DISABLE_MOST_OPTIMIZATIONS): not the trained program's speed]"
            if m.get("optimizations_disabled")
            else ""
        )
    )


def generation_line(cfg: Config, n_steps: int, repeats: int) -> str:
    """What a generation is (population x starts x steps) and the solver settings it runs."""
    p, k = cfg.ga.population, cfg.rollout.n_starts
    w = cfg.world
    return (
        f"generation: population {p} x {k} starts x {n_steps} steps (dt {w.timestep} s, {w.solver} solver, "
        f"{w.iterations} iteration(s), line search {w.ls_iterations}, joint limits "
        f"{'on' if w.joint_limits else 'off'}, contact slots {w.max_contacts or 'one per pair'}); "
        f"median of {repeats} after a warm-up\n"
    )


def warm_start_line(mj: dict[str, Any], probe: dict[str, Any]) -> str:
    """Cold compile (this process) beside warm compile (a fresh process finding the cache)."""
    if "error" in probe:
        return f"  warm start: failed ({probe['error']})"
    return (
        f"  compile: cold {mj['compile_s']:.1f} s (+ trace {mj['trace_s']:.1f} s); warm, in a fresh "
        f"process: compile {probe['compile_s']:.1f} s (+ trace {probe['trace_s']:.1f} s, imports "
        f"{probe['import_s']:.1f} s; process {probe['process_wall_s']:.1f} s)"
    )


def ratio_line(res: dict[str, Any]) -> str:
    """MJX's throughput over native's, per wall second and per CPU-second."""
    return (
        f"MJX / native throughput: {res['mjx_over_native']:.2f}x "
        f"(per CPU-second: {res['mjx_over_native_cpu']:.2f}x)"
    )


def ceiling_line(res: dict[str, Any], engine: str) -> str:
    """The default engine's training throughput over the native open-loop ceiling, and its warm start."""
    return (
        f"training (default engine: {engine}) / native open-loop ceiling: {res['train_over_open_loop']:.2f}x; "
        f"warm start {res['warm_start_s']:.1f} s"
    )


def scaling_line(key: str, value: float, rows: list[dict[str, Any]]) -> str:
    """One scaling row: MJX's figures, and native's speed and the ratio when it ran."""
    mj = rows[0]
    line = row_line(f"  {key} {value:g}: MJX", mj)
    if len(rows) > 1:
        nt = rows[1]
        ratio = mj["env_steps_per_s"] / nt["env_steps_per_s"]
        line += f"  | native {nt['env_steps_per_s'] / 1e3:7.1f}k  MJX/native {ratio:.2f}x"
    return line


def write_json(res: dict[str, Any], path: str) -> None:
    """Write the bench's results as indented JSON, ending in a newline."""
    with open(path, "w") as fh:
        json.dump(res, fh, indent=2)
        fh.write("\n")
