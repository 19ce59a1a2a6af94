"""How sure is a run's verdict: its champion's success when only the last bits change
(quadstep.studies.sensitivity)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from quadstep.cli import common as _cli  # noqa: E402
from quadstep.errors import QuadstepError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = _cli.parser(
        "python experiments/sensitivity.py",
        "For each run directory, run its champion from one of its start sets in both native code "
        "engines (native, and MJX with --mjx) and as R replicates with every weight moved by "
        "ULPS float32 units in the last place; print how many starts succeed in each and how many "
        "change outcome.",
    )
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with best.npz)")
    p.add_argument(
        "--starts", default="heldout", choices=("heldout", "validation", "confirmation"), help="the start set"
    )
    p.add_argument("--replicates", type=_cli.count, default=8, help="replicates R (the first unperturbed)")
    p.add_argument("--ulps", type=_cli.count, default=1, help="float32 ulps each weight moves by")
    p.add_argument("--mjx", action="store_true", help="also judge in MJX (one compilation per run)")
    p.add_argument("--seed", type=_cli.seed, default=0, help="seed of the replicates' noise")
    p.add_argument("--out", type=Path, default=None, help="also write the rows as JSON to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    from quadstep.studies import sensitivity

    flags = {"replicates": "--replicates", "ulps": "--ulps"}
    keys = jax.random.split(jax.random.key(args.seed), len(args.runs))
    rows = []
    try:
        sensitivity.check(args.replicates, args.ulps)
        for key, run in zip(keys, args.runs, strict=True):
            rows.append(sensitivity.run_figures(key, run, args.starts, args.replicates, args.ulps, args.mjx))
            print(f"{run}: paths {rows[-1]['paths']}, replicates {rows[-1]['replicates']}", flush=True)
            if args.out:  # row by row: a bad run directory later in the list loses nothing
                args.out.parent.mkdir(parents=True, exist_ok=True)
                args.out.write_text(json.dumps(rows, indent=2) + "\n")
    except (QuadstepError, ValueError) as e:
        return _cli.error(e, flags)
    print(sensitivity.table(rows))
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
