"""The strategies a run can evolve with: our GAs and evosax's, behind one registry.

evosax minimises, so strategies are told -E.  Our GAs are written against evosax's
population-based interface (evosax's SimpleGA keeps no elites and mutates with std 1.0,
which made no progress here): ``ElitistGA`` passes the best ``elites`` genomes unchanged
into the next generation, where they are scored again from its new starts; the rest are
children of tournament-selected parents, uniform crossover and Gaussian mutation on every
gene.  ``AveragingGA``, the default, ranks a carried elite by the mean of all its scores
instead of its newest, so a good gait survives one unlucky set of starts.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, fields
from typing import Any

import jax
import jax.numpy as jnp
import optax
from evosax import algorithms as ea
from evosax.algorithms.population_based.base import Params as _PopParams
from evosax.algorithms.population_based.base import PopulationBasedAlgorithm
from evosax.algorithms.population_based.base import State as _PopState
from evosax.core.optimizer import clipup
from flax import struct


@dataclass(frozen=True)
class GAConfig:
    """Attributes:
    strategy: one of ``STRATEGIES``.
    population: genomes per generation.
    generations: generations of a run (generation 0 is the prior sample).
    elites: genomes kept unchanged each generation (``GAS``).
    tournament: tournament size for parent selection (``GAS``).
    crossover_rate: chance that a gene comes from the second parent.
    mutation_std: std of the Gaussian mutation (GAs) or of the search
      distribution at the start (ES; open_es keeps it), in genome units.
    learning_rate: the step of the ES optimisers that take one: open_es (optax Adam)
      and pgpe (ClipUp, its speed capped at twice this); the others ignore it.
    generations_per_call: generations scanned in one compiled call (logging,
      checkpoints and Ctrl-C happen between calls).
    champion_candidates: at the end, the best-so-far genome and this many of the
      last generation's best are scored again from ``champion_starts`` fresh
      validation starts, and the best of them becomes best.npz (0: the best-so-far,
      whose record is the maximum of many noisy scores, a winner's curse).
    champion_starts: validation starts of that final choice.
    until_success: after every block, judge the champion candidates on the validation
      starts and stop the run once one succeeds from ``stop_rate`` of them
      (``quadstep.runs.until_success``); ``generations`` is then the most it runs.
    stop_rate: the success from the validation starts, and then from the confirmation
      starts, in both engines, that stops the run; >= ``success.rate`` (0.875: 28 of 32
      starts; at the judgement's 26 of 32 two of ten seeds stopped with gaits that then
      failed it, and replayed on traced runs 28 / 28 was the fastest rule without a false
      stop: ``docs/strategies.md``, "The stop rule: 28 of 32, twice").
    confirm_starts: a candidate that reaches ``stop_rate`` from the validation starts
      stops the run only if it reaches it again from this many confirmation starts
      (their own key): the best of many candidates on one set of starts is a winner's
      curse, and a second, independent set measures the one chosen without it.  The
      final choice of the champion prefers a candidate that passes both (0: no
      confirmation).
    check_first_starts: the check runs the candidates natively from this many of the
      validation starts first, and from the rest only those that can still reach
      ``stop_rate`` (0, or >= ``champion_starts``: every start at once).  With the
      controller in MuJoCo's threads a run's training, stop and champion are those of every
      start at once, bit for bit (each episode's arithmetic is its own), and the check is
      cheaper where most candidates fail the first starts: seed 112 of the unseen seeds
      re-run with it checked in 32 s against 76 s, the same 135 generations
      (``docs/strategies.md``, "The staged check").
    """

    strategy: str = "averaging_ga"
    # 64 genomes and 180 generations (the budget of 128 x 90): on the unseen seeds 211-219
    # it reached a validated gait on 9 of 9 in a median 262 s, 128 on 8 of 9 in 540 s
    # (docs/strategies.md, "The answer")
    population: int = 64
    generations: int = 180
    elites: int = 8
    tournament: int = 3
    crossover_rate: float = 0.5
    mutation_std: float = 0.05
    learning_rate: float = 0.01
    generations_per_call: int = 5
    champion_candidates: int = 8
    champion_starts: int = 32
    until_success: bool = True
    stop_rate: float = 0.875
    confirm_starts: int = 32
    check_first_starts: int = 8

    @property
    def block(self) -> int:
        """Generations one compiled call scans: ``generations_per_call``, at most the run's
        ``generations`` (a longer block would only compute generations the run skips)."""
        return max(1, min(self.generations_per_call, self.generations))


@struct.dataclass
class ElitistState(_PopState):
    pass


@struct.dataclass
class ElitistParams(_PopParams):
    crossover_rate: float
    mutation_std: float


class ElitistGA(PopulationBasedAlgorithm):
    """Elitist GA: keep the best ``num_elites``; tournament, uniform crossover,
    Gaussian mutation for the rest.  evosax interface (minimises)."""

    def __init__(
        self, population_size: int, solution: jax.Array, num_elites: int = 8, tournament_size: int = 3
    ):
        super().__init__(population_size, solution)
        if not 0 <= num_elites < population_size:
            raise ValueError(f"ga.elites={num_elites} must be in [0, population={population_size})")
        self._num_elites = num_elites
        self.tournament_size = tournament_size

    @property
    def _default_params(self) -> ElitistParams:
        return ElitistParams(crossover_rate=0.5, mutation_std=0.05)

    def _init(self, key, params) -> ElitistState:
        return ElitistState(
            population=jnp.full((self.population_size, self.num_dims), jnp.nan),
            fitness=jnp.full((self.population_size,), jnp.inf),
            best_solution=jnp.full((self.num_dims,), jnp.nan),
            best_fitness=jnp.inf,
            generation_counter=0,
        )

    def _ask(self, key, state: ElitistState, params: ElitistParams):
        n_child = self.population_size - self._num_elites
        elites = state.population[self._elite_rows(state)]
        k_tour, k_cross, k_mut = jax.random.split(key, 3)
        entrants = jax.random.randint(k_tour, (2, n_child, self.tournament_size), 0, self.population_size)
        winners = jnp.take_along_axis(
            entrants, jnp.argmin(state.fitness[entrants], axis=-1)[..., None], axis=-1
        )[..., 0]
        p1, p2 = state.population[winners[0]], state.population[winners[1]]
        mask = jax.random.uniform(k_cross, p1.shape) < params.crossover_rate
        children = jnp.where(mask, p2, p1)
        children = children + params.mutation_std * jax.random.normal(k_mut, children.shape)
        return jnp.concatenate([elites, children]), state

    def _elite_rows(self, state: ElitistState) -> jax.Array:
        """The rows of the elites (num_elites,), best first: the next population's first rows."""
        return jnp.argsort(state.fitness)[: self._num_elites]

    def _tell(self, key, population, fitness, state: ElitistState, params) -> ElitistState:
        return state.replace(population=population, fitness=fitness)


@struct.dataclass
class AveragingState(ElitistState):
    evaluations: jax.Array  # (P,) int32: how many generations scored each genome; fitness is their mean


class AveragingGA(ElitistGA):
    """``ElitistGA`` whose elites are ranked by the mean of every score they have had.

    Each generation scores every genome from that generation's new starts, and a carried
    elite's fitness becomes the mean of its scores so far (explicit averaging for a noisy
    fitness).  ElitistGA ranks an elite by its newest score alone: a gait that succeeds
    from 90 % of starts misses one of 4 starts about a third of the time, scores then with
    the crowd of non-walkers and can drop out of the elites for good, while a lucky
    non-walker stays on.  The mean keeps the first and drops the second."""

    def _init(self, key, params) -> AveragingState:
        base = super()._init(key, params)
        shared = {f.name: getattr(base, f.name) for f in fields(base)}
        return AveragingState(**shared, evaluations=jnp.zeros(self.population_size, jnp.int32))

    def _ask(self, key, state: AveragingState, params: ElitistParams):
        population, _ = super()._ask(key, state, params)
        order = self._elite_rows(state)  # their running mean goes on
        n_child = self.population_size - self._num_elites
        carried = state.replace(
            fitness=jnp.concatenate([state.fitness[order], jnp.zeros(n_child, state.fitness.dtype)]),
            evaluations=jnp.concatenate([state.evaluations[order], jnp.zeros(n_child, jnp.int32)]),
        )
        return population, carried

    def _tell(self, key, population, fitness, state: AveragingState, params) -> AveragingState:
        n = state.evaluations + 1
        # a child (n = 1) takes its score (its carried fitness may be init's inf)
        mean = jnp.where(n == 1, fitness, state.fitness + (fitness - state.fitness) / n)
        return state.replace(population=population, fitness=mean, evaluations=n)


def _elitist(cfg: GAConfig, solution):
    s = ElitistGA(cfg.population, solution, cfg.elites, cfg.tournament)
    p = s.default_params.replace(crossover_rate=cfg.crossover_rate, mutation_std=cfg.mutation_std)
    return s, p


def _averaging(cfg: GAConfig, solution):
    s = AveragingGA(cfg.population, solution, cfg.elites, cfg.tournament)
    p = s.default_params.replace(crossover_rate=cfg.crossover_rate, mutation_std=cfg.mutation_std)
    return s, p


def _simple_ga(cfg: GAConfig, solution):
    s = ea.SimpleGA(cfg.population, solution, std_schedule=optax.constant_schedule(cfg.mutation_std))
    return s, s.default_params.replace(crossover_rate=cfg.crossover_rate)


def _open_es(cfg: GAConfig, solution):
    # evosax's defaults (SGD 1e-3, std 1.0) are for unit-scale problems; ours is ~0.05
    s = ea.Open_ES(
        cfg.population, solution, optimizer=optax.adam(cfg.learning_rate),
        std_schedule=optax.constant_schedule(cfg.mutation_std),
    )  # fmt: skip
    return s, s.default_params


def _pgpe(cfg: GAConfig, solution):
    s = ea.PGPE(
        cfg.population, solution, optimizer=clipup(cfg.learning_rate, max_velocity=2 * cfg.learning_rate)
    )
    return s, s.default_params.replace(std_init=cfg.mutation_std)


def _evosax(name: str):
    def make(cfg: GAConfig, solution):
        s = ea.algorithms[name](population_size=cfg.population, solution=solution)
        p = s.default_params
        if hasattr(p, "std_init"):
            p = p.replace(std_init=cfg.mutation_std)
        return s, p

    return make


STRATEGIES = {
    "elitist_ga": _elitist,
    "averaging_ga": _averaging,
    "simple_ga": _simple_ga,
    "gesmr_ga": _evosax("GESMR_GA"),
    "samr_ga": _evosax("SAMR_GA"),
    "mr15_ga": _evosax("MR15_GA"),
    "cma_es": _evosax("CMA_ES"),
    "sep_cma_es": _evosax("Sep_CMA_ES"),
    "open_es": _open_es,
    "snes": _evosax("SNES"),
    "pgpe": _pgpe,
}
"""Strategy names for ``ga.strategy``; all but ``GAS`` are evosax's own."""

GAS = ("elitist_ga", "averaging_ga")
"""Our GAs: ``elites`` and ``tournament`` apply, and the mutation std and crossover rate are
strategy params (a sweep may vary them per run)."""


def make_strategy(cfg: GAConfig, n_genes: int) -> tuple[Any, Any]:
    """(strategy, params) for cfg.strategy; ValueError naming the valid ones."""
    if cfg.strategy not in STRATEGIES:
        near = difflib.get_close_matches(cfg.strategy, STRATEGIES, n=1)
        hint = f" Did you mean {near[0]!r}?" if near else ""
        raise ValueError(f"unknown strategy {cfg.strategy!r}; valid: {', '.join(STRATEGIES)}.{hint}")
    try:
        return STRATEGIES[cfg.strategy](cfg, jnp.zeros(n_genes))
    except AssertionError as e:  # evosax checks shapes with asserts
        raise ValueError(f"strategy {cfg.strategy!r} cannot use population={cfg.population}: {e}") from None
