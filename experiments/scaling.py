"""Scaling on one machine: one process against two (throughput), and a sweep of seeds as one
program against the same runs made one after another (wall time, compile time).

python experiments/scaling.py --out runs/scaling                       # both, default shapes
python experiments/scaling.py --what sweep --seeds 0-9 --generations 5 --out runs/scaling

Every run is a real ``python -m quadstep.train`` (or ``python -m quadstep.sweep``) command in
its own process, timed from outside; throughput is the median of the runs' per-block
env-steps/s (metrics.csv). It writes OUT/scaling.json and prints a Markdown table.
"""

import argparse
import csv
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _cmd(module: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", f"quadstep.{module}", *args]


def _timed(cmds: list[list[str]], env: dict | None = None) -> float:
    """Start every command at once, wait for all; seconds, or SystemExit naming the failure."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in cmds]  # fmt: skip
    for c, p in zip(cmds, procs, strict=True):
        out, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"{' '.join(c)} failed ({p.returncode}): {err.strip()[-600:]}")
    return time.perf_counter() - t0


def _rate(run: Path) -> float:
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    return statistics.median(float(r["env_steps_per_s"]) for r in rows)


def _meta(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


def processes(out: Path, shape: list[str], engine: str) -> list[dict]:
    """The same run in one process (every core) and in two processes on this machine."""
    rows = []
    one = out / f"one-{engine}"
    wall = _timed([_cmd("train", [*shape, "--engine", engine, "--out", str(one), "--overwrite"])])
    rows.append(
        {"layout": "1 process", "engine": engine, "wall_s": round(wall, 1), "env_steps_per_s": _rate(one)}
    )
    two = out / f"two-{engine}"
    shutil.rmtree(two, ignore_errors=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    n_dev = max(1, (os.cpu_count() or 2) // 2)
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_dev}")
    flags = ["--num-processes", "2", "--coordinator", f"127.0.0.1:{port}"]
    wall = _timed([_cmd("train", [*shape, "--engine", engine, "--out", str(two), *flags, "--process-id", str(i)])
                   for i in range(2)], env)  # fmt: skip
    rows.append(
        {"layout": "2 processes", "engine": engine, "wall_s": round(wall, 1), "env_steps_per_s": _rate(two)}
    )
    return rows


def sweep(out: Path, shape: list[str], seeds: list[int]) -> list[dict]:
    """The seeds one after another (train), then as one program (sweep)."""
    seq = out / "sequential"
    walls, compiles = [], []
    for s in seeds:
        run = seq / f"seed{s}"
        walls.append(_timed([_cmd("train", [*shape, "--seed", str(s), "--out", str(run), "--overwrite"])]))
        compiles.append(_meta(run)["compile_s"])
    one = out / "sweep"
    spec = ",".join(map(str, seeds))
    wall = _timed([_cmd("sweep", [*shape, "--seeds", spec, "--out", str(one), "--overwrite"])])
    sweep_compile = _meta(one / f"seed{seeds[0]}")["compile_s"]
    return [
        {"how": f"{len(seeds)} runs one after another", "wall_s": round(sum(walls), 1),
         "compile_s": round(sum(compiles), 1), "per_run_wall_s": [round(w, 1) for w in walls]},
        {"how": f"one sweep of {len(seeds)} runs", "wall_s": round(wall, 1), "compile_s": sweep_compile},
    ]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python experiments/scaling.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--what", default="processes,sweep", help="processes, sweep or both (default)")
    p.add_argument("--generations", type=int, default=10, help="generations of every run (default 10)")
    p.add_argument("--seeds", default="0-9", help="the sweep's seeds, a range a-b or a list (default 0-9)")
    p.add_argument("--engine", default="native", choices=["native", "mjx"], help="engine of the process rows")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a config field for every run"
    )
    p.add_argument("--out", default="runs/scaling", help="where the runs and scaling.json go")
    args = p.parse_args(argv)
    from quadstep.errors import QuadstepError
    from quadstep.studies import reproduction

    try:
        seeds = reproduction.parse_seeds(args.seeds)
    except QuadstepError as e:
        p.error(str(e))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shape = ["--set", f"ga.generations={args.generations}", "--set", "ga.until_success=false"]
    shape += ["--no-video", "--no-plots", "-q"]
    shape += [x for kv in args.set for x in ("--set", kv)]
    result = {"argv": sys.argv, "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M %Z")}
    if "processes" in args.what:
        result["processes"] = processes(out, shape, args.engine)
    if "sweep" in args.what:
        result["sweep"] = sweep(out, shape, seeds)
    (out / "scaling.json").write_text(json.dumps(result, indent=2) + "\n")
    for r in result.get("processes", []):
        print(f"| {r['layout']} | {r['engine']} | {r['env_steps_per_s']:,.0f} | {r['wall_s']} |")
    for r in result.get("sweep", []):
        print(f"| {r['how']} | {r['wall_s']} | {r['compile_s']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
