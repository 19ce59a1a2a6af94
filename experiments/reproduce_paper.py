"""Reproduce the paper's result over many seeds (see ``quadstep.studies.reproduction``).

python experiments/reproduce_paper.py --seeds 0-9 --out runs/reproduce
python experiments/reproduce_paper.py --config experiments/paper_plain.json --out runs/plain
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from quadstep.cli import common as _cli  # noqa: E402
from quadstep.cli.reproduce import main  # noqa: E402

if __name__ == "__main__":
    _cli.exit_process(main())
