"""Side by side: a native training generation stepping every episode to the end, and one
stepping only the episodes still running (``NativeEngine(freeze=True)``, the default).

For each run directory: its newest checkpoint's population from its last generation's
training starts (a late population), and its seed's generation-0 population (random
genomes: the early one).  Each call alternates freeze off / on, ``--repeats`` times; prints
the median seconds of each, their ratio, the share of episode-steps simulated, and whether
the two summaries are identical (they must be, bit for bit).

    python experiments/native_freeze.py runs/strategies_875/elitist/seed8
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from quadstep.cli import common as _cli  # noqa: E402
from quadstep.errors import QuadstepError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser("python experiments/native_freeze.py", (__doc__ or "").split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with a checkpoint)")
    p.add_argument("--repeats", type=_cli.count, default=3, help="timed calls of each mode (median)")
    return p


def populations(run_dir: Path):
    """[(label, genomes (P, G), starts)]: the newest checkpoint's last population, and generation 0's."""
    import jax
    import numpy as np

    from quadstep.evolve import generation as evolve
    from quadstep.model import rollout
    from quadstep.runs import checkpoint
    from quadstep.runs.run import load

    run = load(run_dir)
    gen, path = max(checkpoint.listing(run_dir))  # the newest
    arrays, _ = checkpoint.read(path)
    (key,) = [k for k in arrays if k.endswith("population") and arrays[k].ndim == 2]
    late = np.asarray(arrays[key], np.float32)
    ev = evolve.Evolver(run.world, run.cfg, seed=run.seed, engine="native")
    early = np.asarray(jax.device_get(ev.init().strategy.population), np.float32)  # generation 0's
    return run, [
        (
            f"generation {gen - 1}",
            late,
            rollout.run_starts(run.world, run.cfg, run.seed, "training", gen - 1),
        ),
        ("generation 0", early, rollout.run_starts(run.world, run.cfg, run.seed, "training", 0)),
    ]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import jax
    import numpy as np

    from quadstep.engines import native

    try:
        for run_dir in args.runs:
            run, pops = populations(run_dir)
            for label, genomes, starts in pops:
                starts = jax.tree.map(np.asarray, starts)
                p, k = genomes.shape[0], int(starts.qpos.shape[0])
                engines = {f: native.NativeEngine(run.world, run.cfg, p, k, freeze=f) for f in (False, True)}
                secs, out, stepped = {False: [], True: []}, {}, {}
                for _ in range(max(1, args.repeats)):
                    for f, eng in engines.items():
                        t = time.perf_counter()
                        out[f] = eng.run(genomes, starts).summary
                        secs[f].append(time.perf_counter() - t)
                        stepped[f] = eng.stepped
                same = all(np.array_equal(a, b) for a, b in zip(out[False], out[True], strict=True))
                off, on = statistics.median(secs[False]), statistics.median(secs[True])
                print(
                    f"seed {run.seed}, {label} ({p} x {k} episodes): every step {off:.2f} s, running only "
                    f"{on:.2f} s (x{off / on:.2f}); episode-steps simulated {stepped[True] / stepped[False]:.0%}; "
                    f"summaries identical: {'yes' if same else 'NO'}",
                    flush=True,
                )
    except QuadstepError as e:
        return _cli.error(e)
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
