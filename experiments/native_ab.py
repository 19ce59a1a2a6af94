"""Two checkouts' native training generation side by side: alternate processes of each, and
print every run's env-steps/s, its open-loop ceiling in the same process, and the medians.

Each process times the default config's training generation on the native engine (one
generation a call, ``perf.timing.prepare_generation``) and MuJoCo's bare physics over the
same batch in one call per episode (the machine's open-loop ceiling), ``--repeats`` calls of
each, interleaved.  The ratio new/old of the medians is the figure to quote: the machine's
speed drifts from minute to minute, so the two are measured alternately in one sitting.

    python experiments/native_ab.py OLD_CHECKOUT NEW_CHECKOUT --rounds 4

A checkout is a directory with ``quadstep/`` and its own ``.venv`` (``make setup``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

PROBE = """
import json, sys
import mujoco, numpy as np
from quadstep.perf import timing
try:  # the layout since the model moved to quadstep.model
    from quadstep import config as C
    from quadstep.model import rollout as R, world as W
except ImportError:  # older checkouts
    from quadstep.core import config as C, rollout as R, world as W
cfg = C.replace(C.default_config(), {"ga.generations_per_call": 1})
world = W.load(cfg.world)
gen = timing.prepare_generation(world, cfg, None, "native")
n, steps = cfg.ga.population * cfg.rollout.n_starts, R.n_steps(cfg)
b = mujoco.batch.Batch(world.model, n, nthread=0)
q = b.bind("qpos")
q0 = np.tile(world.model.qpos0, (n, 1))
def ceiling():
    b.reset(); q[:] = q0; b.step(nstep=steps); return {}
rows = timing.measure([gen, timing.Timed("ceiling", ceiling, n * steps, {})], int(sys.argv[1]))
print(json.dumps({r["engine"]: r["env_steps_per_s"] for r in rows}))
"""


def probe(checkout: Path, repeats: int) -> dict[str, float]:
    """One fresh process in ``checkout``: {"native": env-steps/s, "ceiling": env-steps/s}."""
    py = checkout / ".venv" / "bin" / "python"
    r = subprocess.run(
        [str(py), "-c", PROBE, str(repeats)], cwd=checkout, capture_output=True, text=True, check=False
    )
    if r.returncode != 0:
        sys.exit(f"error: the probe failed in {checkout}: {r.stderr.strip().splitlines()[-1:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("old", type=Path, help="the baseline checkout")
    p.add_argument("new", type=Path, help="the checkout to compare")
    p.add_argument("--rounds", type=int, default=4, help="processes of each, alternating")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per process (median)")
    args = p.parse_args()
    for c in (args.old, args.new):
        if not (c / ".venv" / "bin" / "python").is_file():
            sys.exit(f"error: {c} has no .venv: run `make setup` there first")
    got: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    for i in range(args.rounds):
        for name, checkout in (("old", args.old), ("new", args.new)):
            r = probe(checkout, args.repeats)
            got[name].append(r)
            ratio = r["native"] / r["ceiling"]
            print(f"{name} {i + 1}: training {r['native'] / 1e3:6.1f}k steps/s, ceiling "
                  f"{r['ceiling'] / 1e3:6.1f}k, training/ceiling {ratio:.3f}", flush=True)  # fmt: skip
    med = {k: statistics.median(r["native"] for r in v) for k, v in got.items()}
    share = {k: statistics.median(r["native"] / r["ceiling"] for r in v) for k, v in got.items()}
    print(f"median training: old {med['old'] / 1e3:.1f}k, new {med['new'] / 1e3:.1f}k, "
          f"new/old {med['new'] / med['old']:.3f}")  # fmt: skip
    print(f"median training/ceiling: old {share['old']:.3f}, new {share['new']:.3f}")


if __name__ == "__main__":
    main()
