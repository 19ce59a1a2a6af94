"""The strategy study (``quadstep.studies.strategies``): which strategy gets every seed to a gait soonest.

python experiments/strategies.py --search                      # each arm's small parameter search
python experiments/strategies.py --arms default,cma_es --seeds 0-9
python experiments/strategies.py --report-only                 # the table and the plot from what ran
python experiments/strategies.py --report-only --out runs/strategies --export docs/data/strategies
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from quadstep.cli import common as _cli  # noqa: E402
from quadstep.errors import QuadstepError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    from quadstep.studies import strategies as st

    p = _cli.parser(
        "python experiments/strategies.py",
        "Train each strategy (arm) from the same budget of env-steps over several seeds, each run "
        "stopping at its first validated success, and tabulate success and time to success.",
        epilog=f"Arms: {', '.join(a.name for a in st.ARMS)}. A finished run is kept: the same "
        "command continues a study that was stopped.",
    )
    p.add_argument("--arms", default="all", help="comma-separated arms (default: all)")
    p.add_argument("--seeds", default="0-9", help="seeds of the study: a range 0-9 or a list 1,4,7")
    p.add_argument("--out", default="runs/strategies", help="the study's directory")
    p.add_argument(
        "--search", action="store_true", help="run the arms' parameter search (on --search-seeds) first"
    )
    p.add_argument("--search-seeds", default="1000,1001", help="seeds of the search (none of the study's)")
    p.add_argument(
        "--search-budget",
        type=float,
        default=1 / 3,
        help="a search run's budget as a fraction of the study's (default 1/3: 30 default generations)",
    )
    p.add_argument("--no-study", action="store_true", help="stop after the search")
    p.add_argument("--report-only", action="store_true", help="only write the table and the plot from OUT")
    p.add_argument(
        "--export",
        metavar="DIR",
        help="then copy OUT's record (search.json, each arm's config.json, each run's outcome.json) to DIR",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    return _cli.run_main(_main, argv, interrupted=_cli.RESUMABLE)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep.studies import reproduction
    from quadstep.studies import strategies as st

    try:
        arms = st.ARMS if args.arms == "all" else [st.arm(n.strip()) for n in args.arms.split(",")]
        out = Path(args.out)
        if not args.report_only:
            if args.search:
                budget = int(st.BUDGET * args.search_budget)
                st.search(arms, reproduction.parse_seeds(args.search_seeds), out, budget)
            if not args.no_study:
                seeds = reproduction.parse_seeds(args.seeds)
                for a in arms:
                    st.run_arm(a, seeds, out / a.name, st.chosen_setting(out, a))
        out.mkdir(parents=True, exist_ok=True)
        print(st.report(out, arms), end="")
        print(f"wrote {out / 'strategies.md'}, {out / 'strategies.png'}, {out / 'strategies.json'}")
        if args.export:
            print(f"exported {len(st.export(out, Path(args.export)))} files to {args.export}")
    except QuadstepError as e:
        return _cli.error(e)
    return 0


if __name__ == "__main__":
    _cli.exit_process(main())
