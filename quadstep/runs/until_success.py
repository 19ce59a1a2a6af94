"""Stopping at success (``ga.until_success``): each block's candidates judged on validation starts.

After every compiled block the best-so-far genome and the last generation's best
``ga.champion_candidates`` (``evolve.champion_candidates``, the genomes the champion is
chosen from at the end) are run from the ``ga.champion_starts`` validation starts
(``evolve.run_starts(..., "validation")``: neither training's starts nor the held-out
judgement's), and the run stops once one of them succeeds (``success.episode_success``)
from at least ``ga.stop_rate`` of them in both engines (0.85: higher than
``success.rate``, 0.8, which the held-out judgement asks, because a gait that passes the
validation starts just at 0.8 fails the held-out ones about half the time).  The final
judgement, on the held-out starts, is unchanged: a run that stopped is judged as any other.

Each candidate runs first on native MuJoCo (``native_rollout.NativeRollout``, every core,
no compilation); one that reaches ``ga.stop_rate`` there runs again in MJX
(``analysis.Analyser``, compiled on first use: the judgement's engine and shapes), and
its rate is the lower of the two.  Both are needed: a gait evolved on one engine can be
tuned to its last bits (the study's first stop succeeded from 91 % of the held-out starts
natively and 72 % in MJX).  Each genome is checked once (an elite that survives blocks is
not run again), and its result depends only on the genome, so a resumed run stops where
the uninterrupted one did.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from quadstep.core import evolve, success

if TYPE_CHECKING:
    from quadstep.core.config import Config
    from quadstep.core.world import World


class SuccessCheck:
    """``check(state) -> float``: the highest validation success rate (0-1) among the state's
    champion candidates (a candidate's rate: native MuJoCo's, or the lower of native's
    and MJX's where native reaches ``ga.stop_rate``).  Build once per run (it holds a native batch of
    (1 + ga.champion_candidates) x ga.champion_starts episodes).

    Args:
      world, cfg: the run's world and config (``ga.champion_starts`` >= 1).
      seed: the run's seed (its validation starts).
    """

    def __init__(self, world: World, cfg: Config, seed: int):
        from quadstep.core import native_rollout

        if cfg.ga.champion_starts < 1:
            raise ValueError("ga.until_success needs validation starts: set ga.champion_starts >= 1")
        self.cfg = cfg
        self.n = 1 + cfg.ga.champion_candidates
        self.starts = evolve.run_starts(world, cfg, seed, "validation")
        self.engine = native_rollout.NativeRollout(world, cfg, self.n, cfg.ga.champion_starts)
        self.world = world
        self.analyser = None  # MJX, built when a candidate first passes natively
        self.seen: dict[bytes, float] = {}

    def __call__(self, state: evolve.EvolveState) -> float:
        genomes, _, _ = evolve.champion_candidates(state, self.cfg.ga.champion_candidates)
        genomes = np.asarray(genomes, np.float32)
        new = [g for g in _unique(genomes) if g.tobytes() not in self.seen]
        if new:
            batch = np.stack(new + [new[0]] * (self.n - len(new)))  # the batch's shape is fixed
            rates = success.episode_success(self.engine.run(batch, self.starts)).mean(axis=1)
            for g, r in zip(new, rates, strict=False):
                self.seen[g.tobytes()] = min(float(r), self._mjx(g)) if self.succeeded(r) else float(r)
        return max(self.seen[g.tobytes()] for g in genomes)

    def _mjx(self, genome: np.ndarray) -> float:
        from quadstep.core import analysis

        if self.analyser is None:
            self.analyser = analysis.Analyser(self.world, self.cfg)
        return float(self.analyser.evaluate(genome, self.starts).success.mean())

    def succeeded(self, rate: float) -> bool:
        """Whether a validation success rate stops the run (``ga.stop_rate``)."""
        return rate >= self.cfg.ga.stop_rate


def _unique(genomes: np.ndarray) -> list[np.ndarray]:
    out: dict[bytes, np.ndarray] = {}
    for g in genomes:
        out.setdefault(g.tobytes(), g)
    return list(out.values())


def stopped(cfg: Config, metrics: list[dict[str, Any]]) -> bool:
    """Whether a run with these metrics.csv rows stopped at success: until_success is on and
    its last row's validation_success reached ``ga.stop_rate``."""
    if not cfg.ga.until_success or not metrics:
        return False
    rate = metrics[-1].get("validation_success", "")
    return isinstance(rate, int | float) and not np.isnan(rate) and rate >= cfg.ga.stop_rate
