"""Side by side: the stop's native validation of one block's candidates, all validation
starts at once (``ga.check_first_starts=0``) against the first 8 starts first and the rest
only for the candidates that can still pass (``ga.check_first_starts=8``, the default).

For each run directory: the champion candidates of its newest checkpoint (the best-so-far
and the last generation's best ``ga.champion_candidates``: a late check) and 1 + that many
of its seed's generation-0 genomes (random ones: an early check).  Each is checked
``--repeats`` times by each mode, alternating; prints the median seconds of each, their
ratio, how many candidates the staged check ran past the first starts, and both modes'
rates (the same starts, not the same last bits: ``quadstep.runs.until_success``).

    python experiments/check_cost.py runs/unseen100_epyc/population_64/seed105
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
    p = _cli.parser("python experiments/check_cost.py", (__doc__ or "").split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with a checkpoint)")
    p.add_argument("--first", type=_cli.count, default=8, help="ga.check_first_starts of the staged check")
    p.add_argument("--repeats", type=_cli.count, default=3, help="timed checks of each mode (median)")
    return p


def candidates(run) -> list[tuple[str, list]]:
    """[(label, genomes)]: the newest checkpoint's champion candidates, and generation 0's."""
    import jax
    import numpy as np

    from quadstep import config
    from quadstep.errors import RunError
    from quadstep.evolve import generation as evolve
    from quadstep.runs import checkpoint, rundir

    ev = evolve.Evolver(run.world, run.cfg, seed=run.seed, engine="native")
    init = ev.init()
    # the newest checkpoint, checked against the run's config, seed and versions as a resume is
    ck = checkpoint.latest(run.dir, init, config.to_dict(run.cfg), run.seed, rundir.versions())
    if ck is None:
        raise RunError(f"{run.dir} has no checkpoint; name a run directory that training wrote")
    gen, state = ck.generation, ck.state
    late, _, _ = evolve.champion_candidates(state, run.cfg.ga.champion_candidates)
    early = np.asarray(jax.device_get(init.strategy.population), np.float32)
    early = early[: 1 + run.cfg.ga.champion_candidates]
    return [(f"generation {gen - 1}", list(np.asarray(late, np.float32))), ("generation 0", list(early))]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep.runs import until_success
    from quadstep.runs.run import load

    try:
        for run_dir in args.runs:
            run = load(run_dir)
            for label, genomes in candidates(run):
                checks = {  # new for each set: the staged one's batches show whom it ran further
                    f: until_success.SuccessCheck(
                        run.world, run.cfg.replace(**{"ga.check_first_starts": f}), run.seed
                    )
                    for f in (0, args.first)
                }
                secs, rates = {f: [] for f in checks}, {}
                for _ in range(max(1, args.repeats)):
                    for f, check in checks.items():
                        t = time.perf_counter()
                        rates[f] = check._validation(genomes)
                        secs[f].append(time.perf_counter() - t)
                left = max(checks[args.first].rest_engines, default=0)
                whole, staged = statistics.median(secs[0]), statistics.median(secs[args.first])
                print(
                    f"seed {run.seed}, {label} ({len(genomes)} candidates x {run.cfg.ga.champion_starts} starts): "
                    f"all at once {whole:.2f} s, the first {args.first} first {staged:.2f} s (x{staged / whole:.2f}); "
                    f"run past the first starts: {left}; rates at once {[round(float(r), 3) for r in rates[0]]}, "
                    f"staged {[round(float(r), 3) for r in rates[args.first]]}",
                    flush=True,
                )
    except QuadstepError as e:
        return _cli.error(e)
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
