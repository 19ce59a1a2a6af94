"""Side by side: a native training generation with the controller in NumPy between steps
(``native_rollout``) and with it compiled into MuJoCo's threads (``native_threads``).

For each run directory: its newest checkpoint's population from its last generation's
training starts (a late population, most episodes walking to the end), and its seed's
generation-0 population (the early one, many falls).  Each round runs every engine once,
in turn, ``--repeats`` rounds; prints each engine's median seconds, its ratio to NumPy's,
the episode-steps it simulated, and how far its episodes' outcomes are from NumPy's (the
two run the same equations, in float64 against float32, so a chaotic episode can end
otherwise: the share of episodes with the same fallen / reached / crossed, and the
median relative difference of fitness).

    python experiments/native_threads.py runs/reproduce/seed0 --chunks 10,25,50
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from quadstep import _cli  # noqa: E402
from quadstep.errors import QuadstepError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser("python experiments/native_threads.py", (__doc__ or "").split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with a checkpoint)")
    p.add_argument("--repeats", type=_cli.count, default=3, help="timed rounds (median)")
    p.add_argument("--chunks", default="25", help="the threaded engine's steps per call, comma-separated")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import jax
    import numpy as np

    from quadstep.core import native_rollout, native_threads

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from native_freeze import populations

    try:
        chunks = [int(c) for c in args.chunks.split(",")]
    except ValueError:
        return _cli.error(ValueError(f"--chunks {args.chunks!r}: give whole numbers, e.g. 10,25,50"))
    try:
        for run_dir in args.runs:
            run, pops = populations(run_dir)
            for label, genomes, starts in pops:
                starts = jax.tree.map(np.asarray, starts)
                p, k = genomes.shape[0], int(starts.qpos.shape[0])
                engines = {"numpy": native_rollout.NativeRollout(run.world, run.cfg, p, k)}
                for c in chunks:
                    engines[f"threads/{c}"] = native_threads.ThreadedRollout(
                        run.world, run.cfg, p, k, chunk=c
                    )
                secs = {name: [] for name in engines}
                out, stepped = {}, {}
                for _ in range(args.repeats):
                    for name, eng in engines.items():
                        t = time.perf_counter()
                        out[name] = eng.run(genomes, starts)
                        secs[name].append(time.perf_counter() - t)
                        stepped[name] = eng.stepped
                base = statistics.median(secs["numpy"])
                ref = out["numpy"]
                print(f"seed {run.seed}, {label} ({p} x {k} episodes):", flush=True)
                for name in engines:
                    s, o = statistics.median(secs[name]), out[name]
                    same = np.mean(
                        (o.fallen == ref.fallen) & (o.reached == ref.reached) & (o.crossed == ref.crossed)
                    )
                    rel = np.median(np.abs(o.fitness - ref.fitness) / np.maximum(np.abs(ref.fitness), 1.0))
                    print(
                        f"  {name:>11}: {s:6.2f} s (x{base / s:.2f} NumPy's speed), "
                        f"{stepped[name] / 1e6:.2f} M episode-steps, outcomes as NumPy's {same:.0%}, "
                        f"fitness median rel. diff {rel:.1e}",
                        flush=True,
                    )
    except QuadstepError as e:
        return _cli.error(e)
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
