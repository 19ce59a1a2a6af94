"""Stopping at success (``ga.until_success``): each block's candidates judged on validation starts.

After every compiled block the best-so-far genome and the last generation's best
``ga.champion_candidates`` (``evolve.champion_candidates``, the genomes the champion is
chosen from at the end) are run from the ``ga.champion_starts`` validation starts
(``rollout.run_starts(..., "validation")``: neither training's starts nor the held-out
judgement's), and the run stops once one of them succeeds (``success.episode_success``)
from at least ``ga.stop_rate`` of them in both engines and then again from the
``ga.confirm_starts`` confirmation starts, in both engines.  The final judgement, on the
held-out starts, is unchanged: a run that stopped is judged as any other.

Why each stage:
- Native MuJoCo first (``engines.native``, every core, no compilation), then, for a
  candidate that passes there, MJX (``engines.mjx.MJXEngine``, compiled on first use: the
  judgement's engine and shapes): a gait evolved on one engine can be tuned to its last
  bits (the study's first stop succeeded from 91 % of the held-out starts natively and
  72 % in MJX).
- The confirmation starts: the best of nine candidates, checked every block, on one set
  of 32 starts, is a winner's curse (seed 4 of the study passed 29 of 32 validation
  starts and 25 of 32 held-out ones); a second set, looked at only for the candidate that
  passed the first, measures it with less of that bias.  Both sets ask ``ga.stop_rate``
  (28 of 32), above the judgement's 26: a gait whose true rate is near 80 % passes a set
  of 32 starts about half the time, and at 26 / 26 two of the study's ten seeds stopped
  with such a gait (``docs/strategies.md``, "The stop rule: 28 of 32, twice", with the
  replay of other rules on traced runs).

- The first validation starts (``ga.check_first_starts``, 8 by default): a candidate
  that has failed more of them than ``ga.stop_rate`` allows of all the validation starts
  cannot pass, and is not run from the rest.  The starts and the bar are those of all
  starts at once, and so are the rates, bit for bit: a native episode's arithmetic is its
  own, whatever batch it runs in.

A candidate's rate is the lowest of those it was run to (a stage is run only if the ones
before it passed); one left after the first validation starts shows its rate from them,
below ``ga.stop_rate``.  Each genome is checked once (an elite that survives blocks is not run
again), and its result depends only on the genome, so a resumed run stops where the
uninterrupted one did.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from quadstep import engines
from quadstep.evolve import curriculum
from quadstep.evolve import generation as evolve
from quadstep.model import rollout

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World


class SuccessCheck:
    """``check(state) -> float``: the highest check rate (0-1) among the state's champion
    candidates; a candidate's rate is the lowest of its success rates from the validation
    starts (native, then MJX) and the confirmation starts (native, then MJX), each stage
    run only where the ones before it reached ``ga.stop_rate``.  Build once per run (it
    holds a native batch of (1 + ga.champion_candidates) x ga.champion_starts episodes).

    Args:
      world, cfg: the run's world and config (``ga.champion_starts`` >= 1).
      seed: the run's seed (its validation and confirmation starts).
    """

    def __init__(self, world: World, cfg: Config, seed: int):
        if cfg.ga.champion_starts < 1:
            raise ValueError("ga.until_success needs validation starts: set ga.champion_starts >= 1")
        self.world, self.cfg = world, cfg
        self.n = 1 + cfg.ga.champion_candidates
        self.starts = rollout.run_starts(world, cfg, seed, "validation")
        self.confirmation = (
            rollout.run_starts(world, cfg, seed, "confirmation") if cfg.ga.confirm_starts else None
        )
        k, first = cfg.ga.champion_starts, cfg.ga.check_first_starts
        self.first = first if 0 < first < k else k
        # the fewest validation successes that reach ga.stop_rate (k + 1: none does)
        self.need = next((c for c in range(k + 1) if reached(cfg, c / k)), k + 1)
        self.head = _take(self.starts, slice(0, self.first))  # the first stage's starts
        self.tail = _take(self.starts, slice(self.first, k))  # the rest (none unstaged)
        self.engine = engines.make(world, cfg, self.n, self.first, name="native")
        self.rest_engines: dict[int, Any] = {}  # native, m x the other starts, built by m
        self.confirm_engine = None  # native, 1 x ga.confirm_starts, built on first use
        self.mjx = None  # MJX, built when a candidate first passes natively
        self.seen: dict[bytes, float] = {}

    def __call__(self, state: evolve.EvolveState) -> float:
        genomes, _, _ = evolve.champion_candidates(state, self.cfg.ga.champion_candidates)
        genomes = np.asarray(genomes, np.float32)
        new = [g for g in _unique(genomes) if g.tobytes() not in self.seen]
        if new:
            for g, r in zip(new, self._validation(new), strict=True):
                self.seen[g.tobytes()] = self._later_stages(g, float(r))
        return max(self.seen[g.tobytes()] for g in genomes)

    def _validation(self, new: list[np.ndarray]) -> np.ndarray:
        """(len(new),) native success rates from the validation starts: from the first
        ``self.first`` of them, then from the rest for those that can still pass."""
        k, first = self.cfg.ga.champion_starts, self.first
        batch = np.stack(new + [new[0]] * (self.n - len(new)))  # the batch's shape is fixed
        ok = self.engine.run(batch, self.head).success[: len(new)]  # (m, first)
        rates = ok.mean(axis=1)
        if first == k:
            return rates
        wins = ok.sum(axis=1)
        can_pass = wins + (k - first) >= self.need
        rates[~can_pass] = np.minimum(rates[~can_pass], (self.need - 1) / k)  # shown below the bar
        alive = np.flatnonzero(can_pass)
        if alive.size:
            m = alive.size
            if m not in self.rest_engines:
                self.rest_engines[m] = engines.make(self.world, self.cfg, m, k - first, name="native")
            rest = self.rest_engines[m].run(batch[alive], self.tail)
            rates[alive] = (wins[alive] + rest.success.sum(axis=1)) / k
        return rates

    def _later_stages(self, genome: np.ndarray, rate: float) -> float:
        """The candidate's rate after the stages that follow native validation's ``rate``."""
        stages = [lambda: self._mjx(genome, self.starts)]
        if self.confirmation is not None:
            stages += [
                lambda: self._native_confirmation(genome),
                lambda: self._mjx(genome, self.confirmation),
            ]
        for stage in stages:
            if not reached(self.cfg, rate):
                break
            rate = min(rate, stage())
        return rate

    def _mjx(self, genome: np.ndarray, starts: Any) -> float:
        if self.mjx is None:
            self.mjx = engines.make(self.world, self.cfg, name="mjx", record=True)
        return float(self.mjx.evaluate(genome, starts).success.mean())

    def _native_confirmation(self, genome: np.ndarray) -> float:
        if self.confirm_engine is None:
            self.confirm_engine = engines.make(
                self.world, self.cfg, 1, self.cfg.ga.confirm_starts, name="native"
            )
        return float(self.confirm_engine.evaluate(genome, self.confirmation).success.mean())


def reached(cfg: Config, rate: Any) -> Any:
    """Whether a check rate (0-1; a float, or an array of them elementwise) stops the run:
    it reaches ``ga.stop_rate`` (NaN never does)."""
    return rate >= cfg.ga.stop_rate


def _take(starts: Any, index: slice) -> Any:
    """The starts ``index`` of a ``rollout.Start`` (every leaf's leading axis is its starts)."""
    return jax.tree.map(lambda a: np.asarray(a)[index], starts)


def _unique(genomes: np.ndarray) -> list[np.ndarray]:
    out: dict[bytes, np.ndarray] = {}
    for g in genomes:
        out.setdefault(g.tobytes(), g)
    return list(out.values())


def passed(cfg: Config, metrics: list[dict[str, Any]]) -> bool:
    """Whether the last of these metrics.csv rows holds a passed check: until_success is on
    and its validation_success (the block's check rate) reached ``ga.stop_rate``."""
    if not cfg.ga.until_success or not metrics:
        return False
    rate = metrics[-1].get("validation_success", "")
    return isinstance(rate, int | float) and not np.isnan(rate) and reached(cfg, rate)


def stopped(cfg: Config, metrics: list[dict[str, Any]]) -> bool:
    """Whether a run with these metrics.csv rows stopped at success: its last row's check
    passed (``passed``), at the last stage of its curriculum (``quadstep.evolve.curriculum``)."""
    return passed(cfg, metrics) and row_stage(metrics[-1]) == curriculum.n_stages(cfg) - 1


def stage_at(cfg: Config, metrics: list[dict[str, Any]]) -> int:
    """The curriculum stage (0-based) of the generation after these metrics rows: the last
    row's (0 without a curriculum, and for rows of before curricula), one up where that
    row's check passed below the last stage."""
    if not metrics:
        return 0
    stage = row_stage(metrics[-1])
    return stage + 1 if stage < curriculum.n_stages(cfg) - 1 and passed(cfg, metrics) else stage


def stage_figures(cfg: Config, metrics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """summary.json's "curriculum": per stage reached, its value of ``curriculum.key``, its
    first and last generation, whether its check passed, and the elapsed_s of its last row
    (for a passed stage: its time to success, from the command's start)."""
    values = curriculum.values(cfg)
    out = []
    for stage, value in enumerate(values):
        rows = [r for r in metrics if row_stage(r) == stage]
        if not rows:
            break
        out.append({
            "stage": stage,
            "value": value,
            "from_generation": int(rows[0]["generation"]),
            "to_generation": int(rows[-1]["generation"]),
            "passed": passed(cfg, rows),
            "elapsed_s": float(rows[-1]["elapsed_s"]),
        })  # fmt: skip
    return out


def row_stage(row: dict[str, Any]) -> int:
    """A metrics row's curriculum stage: 0 where it has none (a row of before curricula, or
    NaN, as a checkpoint fills a column its older rows lack)."""
    stage = row.get("stage", 0)
    return int(stage) if isinstance(stage, int | float) and stage == stage else 0
