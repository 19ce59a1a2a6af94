"""The terrain study (``quadstep.studies.terrain``): how high the controller climbs, stairs,
a slope, and one controller for all.

python experiments/terrain.py --cases h0.25,h0.50 --seeds 0     # train, then judge
python experiments/terrain.py --judge-only                       # judge what ran, and report
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from quadstep.cli import common as _cli  # noqa: E402
from quadstep.errors import QuadstepError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    from quadstep.studies import terrain as tr

    p = _cli.parser(
        "python experiments/terrain.py",
        "Train a controller per terrain case (specialists at step heights, stairs, a slope, "
        "generalists over drawn terrains), judge every champion on every step height and the "
        "generalists on held-out terrains inside and outside their range, in MJX and native "
        "MuJoCo, and write the tables and figures.",
        epilog="Cases: " + "; ".join(f"{c.name} ({c.about})" for c in tr.CASES) + ". A finished run "
        "or judgement is kept: the same command continues a study that was stopped.",
    )
    p.add_argument("--cases", default="all", help="comma-separated cases (default: all)")
    p.add_argument("--seeds", default="0", help="seeds: a range 0-4 or a list 1,4,7 (default 0)")
    p.add_argument("--out", default="runs/terrain", help="the study's directory")
    p.add_argument("--judge-only", action="store_true", help="train nothing: judge and report what ran")
    p.add_argument("--no-gif", action="store_true", help="skip the GIF of the highest climb")
    return p


def main(argv: list[str] | None = None) -> int:
    return _cli.run_main(_main, argv, interrupted=_cli.RESUMABLE)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep.studies import reproduction
    from quadstep.studies import terrain as tr

    try:
        cases = list(tr.CASES) if args.cases == "all" else [tr.case(n.strip()) for n in args.cases.split(",")]
        seeds = reproduction.parse_seeds(args.seeds)
        out = Path(args.out)
        if not args.judge_only:
            tr.train(cases, seeds, out)
        judged = tr.judge_all(out, cases, seeds)
        print(tr.report(out, judged, cases, gif=not args.no_gif), end="")
    except QuadstepError as e:
        return _cli.error(e)
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
