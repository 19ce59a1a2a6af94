"""How sure is a verdict: a champion's success from a start set when only the last bits change.

An episode of 1,500 steps is a chaotic function of its inputs: a change in the last bits
of a genome's weights moves its first controls by about a float32 ulp (6e-8), its states
by 1e-8 m after the first step, and on a marginal gait some episodes then end differently
after a thousand steps.  So a success count from K starts has a spread that no choice of
starts removes; a bar such as 28 of 32 is only as sharp as that spread.

``spread`` measures it: R replicates of one genome, replicate 0 as it is and each other
with every weight moved by ``ulps`` units in the last place of its float32 value (one by
default: the smallest change there is, far below anything the GA selects on: its
mutation step is 0.05), in a random direction, every replicate from the same starts in
the native training engine.  The starts on which the replicates disagree are the
chaotic ones; the range of the success counts is the verdict's floor.  ``paths`` gives
one genome's per-start success in each engine.

    python experiments/sensitivity.py runs/strategies_875/elitist/seed*   # (see --help)
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import numpy as np

from quadstep import engines
from quadstep.model import rollout
from quadstep.runs.run import load

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.rollout import Start
    from quadstep.model.world import World


class Spread(NamedTuple):
    """R replicates of one genome from the same K starts.

    success: (R, K) bool, replicate 0 the genome itself.  counts: (R,) successes per
    replicate.  chaotic: (K,) bool, the starts whose outcome differs between replicates.
    fitness: (R, K) float32, eq 9 per episode.
    """

    success: np.ndarray
    counts: np.ndarray
    chaotic: np.ndarray
    fitness: np.ndarray


def spread(
    key: jax.Array,
    world: World,
    cfg: Config,
    genome: np.ndarray,
    starts: Start,
    replicates: int = 8,
    ulps: int = 1,
) -> Spread:
    """Per-start success of ``replicates`` copies of ``genome`` (n_genes,), all but the
    first with every weight moved by ``ulps`` float32 units in the last place, up or down
    at random (from ``key``), from ``starts`` (K starts) in the native engine (one batch of
    R x K episodes, each as it would run alone)."""
    check(replicates, ulps)
    g = np.asarray(genome, np.float32)
    if g.shape != (cfg.ann.n_genes,):
        raise ValueError(f"genome of shape {g.shape}: pass one genome ({cfg.ann.n_genes},)")
    sign = np.where(np.asarray(jax.random.bernoulli(key, 0.5, (replicates - 1, g.size))), 1, -1)
    # np.spacing: the float32 gap from each weight to the next one away from zero
    genomes = np.concatenate([g[None], g[None] + (sign * ulps * np.spacing(g)).astype(np.float32)])
    k = int(np.shape(starts.qpos)[0])
    ev = engines.make(world, cfg, replicates, k, name="native").run(genomes, starts)
    ok = ev.success
    return Spread(ok, ok.sum(axis=1), (ok != ok[:1]).any(axis=0), np.asarray(ev.summary.fitness))


def check(replicates: int, ulps: int) -> None:
    """ValueError unless replicates >= 1 and ulps >= 0 (integers)."""
    if not (isinstance(replicates, int) and replicates >= 1):
        raise ValueError(f"replicates={replicates!r}: need an integer >= 1 (the genome itself)")
    if not (isinstance(ulps, int) and ulps >= 0):
        raise ValueError(f"ulps={ulps!r}: the perturbation is a whole number of float32 ulps >= 0")


def paths(
    world: World, cfg: Config, genome: np.ndarray, starts: Start, mjx: bool = False
) -> dict[str, np.ndarray]:
    """One genome's per-start success (K,) bool in each engine: "native" (the training
    engine, the stop's check and the native judgement) and, with ``mjx``, "mjx" (the
    held-out judgement)."""
    g = np.asarray(genome, np.float32)
    k = int(np.shape(starts.qpos)[0])
    out = {"native": engines.make(world, cfg, 1, k, name="native").evaluate(g, starts).success}
    if mjx:
        out["mjx"] = np.asarray(
            engines.make(world, cfg, 1, k, name="mjx", record=True).evaluate(g, starts).success
        )
    return out


def run_figures(key: jax.Array, run_dir: str | Path, which: str = "heldout", replicates: int = 8,
                ulps: int = 1, mjx: bool = False) -> dict[str, Any]:  # fmt: skip
    """A run's champion (best.npz) from one of its start sets (``rollout.START_SETS``): the
    successes in each code path and over the perturbed replicates, and the bar it is judged
    by there (``success.rate`` for the held-out starts, ``ga.stop_rate`` for the others).
    JSON-able.  ValueError (before anything runs) for a run without a champion or without
    that start set, or bad replicates / ulps."""
    check(replicates, ulps)
    run = load(run_dir)
    g = run.best_genome
    if g is None:
        raise ValueError(f"{run_dir} holds no best genome (best.npz): train the run first")
    starts = rollout.run_starts(run.world, run.cfg, run.seed, which)  # names the sets if unknown
    if int(np.shape(starts.qpos)[0]) < 1:
        raise ValueError(f"{run_dir} has no {which} starts (its config sets 0 of them): choose heldout")
    by_path = paths(run.world, run.cfg, g, starts, mjx)
    s = spread(key, run.world, run.cfg, g, starts, replicates, ulps)
    n = int(len(s.chaotic))
    rate = run.cfg.success.rate if which == "heldout" else run.cfg.ga.stop_rate
    return {
        "run": str(run_dir),
        "seed": run.seed,
        "starts": which,
        "n": n,
        "paths": {name: int(ok.sum()) for name, ok in by_path.items()},
        "paths_disagree": int((by_path["native"] != by_path["mjx"]).sum()) if "mjx" in by_path else 0,
        "replicates": [int(c) for c in s.counts],
        "ulps": ulps,
        "chaotic_starts": int(s.chaotic.sum()),
        "bar": int(np.ceil(rate * n - 1e-9)),
    }


def table(rows: list[dict[str, Any]]) -> str:
    """A markdown table of ``run_figures`` rows."""
    mjx = any("mjx" in r["paths"] for r in rows)
    head = ["seed", "starts", "bar", "native", *(["MJX", "engines disagree"] if mjx else []),
            "replicates: min / median / max (R)", "chaotic starts"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        c, p, n = np.array(r["replicates"]), r["paths"], r["n"]
        cells = [str(r["seed"]), r["starts"], f"{r['bar']}/{n}", f"{p['native']}/{n}"]
        cells += [f"{p.get('mjx', '-')}/{n}", str(r["paths_disagree"])] if mjx else []
        cells += [f"{c.min()} / {np.median(c):g} / {c.max()} ({len(c)})"]
        cells.append(str(r["chaotic_starts"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
