"""Trace default runs and compare rules for the stop at success (quadstep.studies.stop_rule)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from quadstep.cli import common as _cli


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python experiments/stop_rule.py",
        description=(
            "Run the default config over seeds, every block of every generation, recording each "
            "champion candidate's success from the validation, confirmation and held-out starts in "
            "both engines; then replay rules for ga.until_success on the traces: when each would "
            "have stopped and whether its genome passes the held-out judgement."
        ),
        formatter_class=_cli.HelpFormatter,
    )
    p.add_argument("--seeds", default="0-9", help="seeds: a range 0-9 or a list 1,4,7")
    p.add_argument(
        "--out", default="runs/stop_rule", help="where the traces (seedN.json) and stop_rule.md go"
    )
    p.add_argument(
        "--floor",
        type=float,
        default=0.8,
        help="native validation success from which a candidate is traced in full",
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a config override (as train's)"
    )
    p.add_argument(
        "--report-only", action="store_true", help="only write stop_rule.md from the traces in OUT"
    )
    a = p.parse_args(argv)
    from quadstep import config
    from quadstep.studies import reproduction, stop_rule

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = reproduction.parse_seeds(a.seeds)
    cfg = config.override(config.default_config(), a.set)
    for seed in [] if a.report_only else seeds:
        path = out / f"seed{seed}.json"
        if not path.exists():
            path.write_text(json.dumps(stop_rule.trace(cfg, seed, a.floor)))
    traces = [
        json.loads((out / f"seed{s}.json").read_text()) for s in seeds if (out / f"seed{s}.json").exists()
    ]
    text = f"# Stop rules replayed on {len(traces)} traced seeds\n\n{stop_rule.table(traces)}\n"
    (out / "stop_rule.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
