"""Evolution: strategies (evosax) and a GA generation as one compiled function.

A generation is ask -> evaluate (population x K starts, one vmapped scan) ->
tell, jitted; ``make_block`` scans it over several generations per call, and
the host logs between calls (the purejaxrl shape).  Every key is derived from
the run's seed: generation g uses ``fold_in(train_key, g)`` split into named
subkeys (ask, starts, tell), so any generation can be re-run on its own, and a
run resumed at generation g continues exactly as it would have.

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
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from evosax import algorithms as ea
from evosax.algorithms.population_based.base import (
    Params as _PopParams,
)
from evosax.algorithms.population_based.base import (
    PopulationBasedAlgorithm,
)
from evosax.algorithms.population_based.base import (
    State as _PopState,
)
from flax import struct

from quadstep.core import ann, rollout

if TYPE_CHECKING:
    from quadstep.core.config import Config
    from quadstep.core.world import World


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
      stop: ``docs/strategies.md``).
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
      (``docs/strategies.md``).
    """

    strategy: str = "averaging_ga"
    # 64 genomes and 180 generations (the budget of 128 x 90): on the unseen seeds 211-219
    # it reached a validated gait on 9 of 9 in a median 262 s, 128 on 8 of 9 in 540 s
    # (docs/strategies.md, "population_64 beside the default")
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
    from evosax.core.optimizer import clipup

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


class EvolveState(NamedTuple):
    """Everything a run carries between generations.

    strategy: the evosax state.  generation: the next generation's index.
    best_genome (G,), best_fitness (E, maximised), best_generation: the best
    genome ever scored, the generation that scored it (its starts are that
    generation's, so re-evaluating it there gives best_fitness again).
    """

    strategy: Any
    generation: jax.Array
    best_genome: jax.Array
    best_fitness: jax.Array
    best_generation: jax.Array


class GenMetrics(NamedTuple):
    """Per-generation figures (scalars), fitness is E (higher is better).

    best, mean, std, worst, q25, median, q75: of the population's fitness.
    best_genome (G,): the generation's best genome (the run keeps those that
    raised the best-so-far, ``best_history.npz``).
    """

    generation: jax.Array
    best: jax.Array
    mean: jax.Array
    std: jax.Array
    worst: jax.Array
    q25: jax.Array
    median: jax.Array
    q75: jax.Array
    best_ever: jax.Array
    best_final_distance: jax.Array
    best_reached: jax.Array
    reached: jax.Array
    fallen: jax.Array
    unstable: jax.Array
    best_genome: jax.Array

    def row(self, j: int) -> dict[str, int | float]:
        """Generation j of a block's stacked metrics as Python scalars (without the genome):
        a metrics.csv row, less its wall-clock columns."""
        return {f: np.asarray(getattr(self, f)[j]).item() for f in self._fields if f != "best_genome"}


def strongly_typed(tree: Any) -> Any:
    """The pytree with every leaf a strongly typed array (weak types dropped).

    evosax builds some leaves from Python scalars (weakly typed); a fresh state and
    one read back from a checkpoint then have the same avals, so one compiled block
    serves both and a resumed run computes exactly what an uninterrupted one does.
    """
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


class Keys(NamedTuple):
    """The run's named keys: init (prior sample), train (generations), heldout
    (success judged on starts that training never saw), validation (the final
    choice of the champion among the last elites; never used for the judgement)."""

    init: jax.Array
    train: jax.Array
    heldout: jax.Array
    validation: jax.Array


def run_keys(seed: int) -> Keys:
    """The run's named keys, split from ``jax.random.key(seed)``."""
    return Keys(*jax.random.split(jax.random.key(seed), 4))


def champion_candidates(state: EvolveState, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The genomes the champion is chosen from: the best-so-far genome, the n best of
    the last generation (population-based strategies keep it in their state) and, for a
    distribution-based strategy (an ES), its mean, which it never scored itself.

    Returns numpy (genomes (C, G), their training fitness E (C,; NaN for the mean),
    generation (C,)).
    The last generation's genomes were scored from that generation's starts; an
    elite that survives many generations has been re-scored from new starts each
    time, so its last score is no luckier than any other (with ``AveragingGA`` its
    fitness here is the mean of those scores).
    """
    g = [np.asarray(state.best_genome)]
    f = [float(state.best_fitness)]
    gen = [int(state.best_generation)]
    st = state.strategy
    if n > 0 and hasattr(st, "population") and hasattr(st, "fitness"):
        fit = -np.asarray(st.fitness)  # evosax minimises -E
        pop = np.asarray(st.population)
        for i in np.argsort(-fit)[:n]:
            if np.isfinite(fit[i]) and not np.array_equal(pop[i], g[0]):
                g.append(pop[i])
                f.append(float(fit[i]))
                gen.append(int(state.generation) - 1)
    mean = np.asarray(getattr(st, "mean", np.nan), np.float32)
    if (
        n > 0
        and mean.shape == g[0].shape
        and np.isfinite(mean).all()
        and not any(np.array_equal(mean, x) for x in g)
    ):
        g.append(mean)
        f.append(np.nan)
        gen.append(int(state.generation) - 1)
    return np.stack(g), np.array(f, np.float32), np.array(gen, np.int32)


def generation_keys(keys: Keys, generation: int | jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(ask, starts, tell) keys of one generation."""
    k_ask, k_starts, k_tell = jax.random.split(jax.random.fold_in(keys.train, generation), 3)
    return k_ask, k_starts, k_tell


START_SETS = ("training", "heldout", "validation", "confirmation")
"""The start sets of a run, each from its own key: "training" (a generation's
``rollout.n_starts``), "heldout" (``success.heldout_starts``, the judgement's),
"validation" (``ga.champion_starts``, the champion's choice and the stop at success),
"confirmation" (``ga.confirm_starts``, a second check of a candidate that passed
validation; its key is folded from the validation key, so that the run's four keys,
and every run made before it existed, stay as they were)."""


def run_starts(
    world: World, cfg: Config, keys: Keys | int, which: str, generation: int | jax.Array = 0
) -> rollout.Start:
    """One of a run's start sets (``START_SETS``), from the run's keys (or its seed).

    generation: whose training starts ("training" only).  Returns a ``rollout.Start``
    with a leading axis of the set's size.
    """
    keys = run_keys(keys) if isinstance(keys, int) else keys
    if which == "training":
        _, k_starts, _ = generation_keys(keys, generation)
        return rollout.sample_starts(world, cfg, k_starts, cfg.rollout.n_starts)
    if which == "heldout":
        return rollout.sample_starts(world, cfg, keys.heldout, cfg.success.heldout_starts)
    if which == "validation":
        return rollout.sample_starts(world, cfg, keys.validation, cfg.ga.champion_starts)
    if which == "confirmation":
        return rollout.sample_starts(
            world, cfg, jax.random.fold_in(keys.validation, 1), cfg.ga.confirm_starts
        )
    raise ValueError(f"start set {which!r}: choose one of {', '.join(START_SETS)}")


def shardings(engine: str, n_devices: int | None = None) -> tuple[Any, Any]:
    """``devices.batch_shardings`` for an engine's generation: the native engine runs on
    one JAX device per process (its batch uses every core), MJX over ``n_devices`` per
    process (None: all)."""
    from quadstep import devices

    return devices.batch_shardings(1 if rollout.resolve_engine(engine) == "native" else n_devices)


def _native_threads() -> int:
    """The native batch's threads: every core (0), or a share of them for each of a run's
    processes on this host."""
    from quadstep import devices, distributed

    if distributed.process_count() == 1:
        return 0
    return max(1, devices.cpu_count() // distributed.local_processes())


class Evolver:
    """Builds the jitted pieces of a run for one world and config.

    engine: "mjx" or "native" (``rollout.resolve_engine``); ``native`` is then its
    ``NativeRollout`` (None with MJX). sharding: MJX splits the population x starts
    episodes over it, native the population (one device per process, ``shardings``).
    ``init()`` makes generation 0's state; ``block(mx, state, n_total)`` runs
    ``ga.generations_per_call`` generations (those at or past n_total are
    skipped, so the last block needs no second compilation) and returns the
    state and stacked GenMetrics.
    """

    def __init__(
        self, world: World, cfg: Config, seed: int, sharding: Any = None, replicated: Any = None,
        engine: str = "mjx",
    ):  # fmt: skip
        self.world, self.cfg = world, cfg
        self.sharding, self.replicated = sharding, replicated
        self.keys = run_keys(seed)
        self.strategy, self.params = make_strategy(cfg.ga, cfg.ann.n_genes)
        self.population_based = isinstance(self.strategy, PopulationBasedAlgorithm)
        self.engine = rollout.resolve_engine(engine)
        self.native = None
        if self.engine == "native":  # the episodes on mujoco.batch, every core; the GA stays jitted
            from quadstep.core import native_rollout

            # several processes: each runs its share of the population (``native_rollout.shard``)
            n = 1 if sharding is None else sharding.mesh.size
            self.native = native_rollout.make(
                world, cfg, cfg.ga.population // n, cfg.rollout.n_starts, nthread=_native_threads()
            )
            self.evaluate = native_rollout.shard(native_rollout.make_evaluate(self.native), sharding)
        else:
            self.evaluate = rollout.make_evaluate(world, cfg, sharding)
        self.block = jax.jit(self._block)
        self._init_jit = jax.jit(self._init)  # one call, not dozens of op-by-op compiles

    def mesh_devices(self) -> list[Any]:
        """The devices the generation is split over, in mesh order ([] for one device)."""
        return [] if self.sharding is None else list(self.sharding.mesh.devices.flat)

    def model(self) -> Any:
        """The mjx.Model ``block`` takes, placed like the state (None for the native engine,
        whose batch holds its own model: no MJX import for it)."""
        if self.engine == "native":
            return None
        from quadstep import _mjx

        mx = _mjx.put_model(self.world.model)
        if self.replicated is None:
            return mx
        if jax.process_count() > 1:  # placed from the host: CPU backends cannot send across processes
            mx = jax.device_get(mx)
        return jax.device_put(mx, self.replicated)

    def init(self) -> EvolveState:
        """Generation 0's state: the prior sample (its first genome the prior mean), the
        strategy initialised on it."""
        return self._init_jit()

    def _init(self) -> EvolveState:
        cfg = self.cfg
        k_sample, k_state = jax.random.split(self.keys.init)
        genomes = ann.sample(cfg.ann, k_sample, cfg.ga.population)
        genomes = genomes.at[0].set(ann.prior_mean(cfg.ann))
        if self.population_based:
            inf = jnp.full((cfg.ga.population,), jnp.inf)
            sstate = self.strategy.init(k_state, genomes, inf, self.params)
        else:
            sstate = self.strategy.init(k_state, ann.prior_mean(cfg.ann), self.params)
        es = EvolveState(
            strategy=sstate,
            generation=jnp.array(0, jnp.int32),
            best_genome=genomes[0],
            best_fitness=jnp.array(-jnp.inf, jnp.float32),
            best_generation=jnp.array(-1, jnp.int32),
        )
        return strongly_typed(es)

    def starts(self, generation: int | jax.Array) -> rollout.Start:
        """The generation's training starts (K = ``rollout.n_starts``)."""
        return run_starts(self.world, self.cfg, self.keys, "training", generation)

    def _generation(
        self, mx, es: EvolveState, keys: Keys | None = None, params: Any = None, evaluate: Any = None
    ) -> tuple[EvolveState, GenMetrics]:
        # keys, params, evaluate: the run's own by default; ``quadstep.core.sweep`` passes each
        # run's keys and strategy params as vmapped arrays, and an evaluate for all runs at once
        keys = self.keys if keys is None else keys
        params = self.params if params is None else params
        evaluate = self.evaluate if evaluate is None else evaluate
        k_ask, _, k_tell = generation_keys(keys, es.generation)
        asked, sstate = self.strategy.ask(k_ask, es.strategy, params)
        if self.population_based:
            # generation 0 scores the prior sample that init() stored
            asked = jnp.where(es.generation == 0, es.strategy.population, asked)
        summary = evaluate(mx, asked, run_starts(self.world, self.cfg, keys, "training", es.generation))
        if self.replicated is not None:
            # gathered before any reduction: a mean over shards would sum in another order
            summary = jax.lax.with_sharding_constraint(summary, self.replicated)
        fit = rollout.aggregate(self.cfg, summary.fitness)
        # NaN never reaches the strategy or the best genome: a non-finite fitness, or a
        # genome the strategy made non-finite, scores 0 (the worst E); identity otherwise
        fit = jnp.where(jnp.isfinite(fit) & jnp.isfinite(asked).all(axis=1), fit, 0.0)
        sstate, _ = self.strategy.tell(k_tell, asked, -fit, sstate, params)
        i = jnp.argmax(fit)
        better = fit[i] > es.best_fitness
        es = EvolveState(
            strategy=sstate,
            generation=es.generation + 1,
            best_genome=jnp.where(better, asked[i], es.best_genome),
            best_fitness=jnp.where(better, fit[i], es.best_fitness),
            best_generation=jnp.where(better, es.generation, es.best_generation),
        )
        m = GenMetrics(
            generation=es.generation - 1,
            best=fit[i],
            mean=fit.mean(),
            std=fit.std(),
            worst=fit.min(),
            q25=jnp.percentile(fit, 25.0),
            median=jnp.median(fit),
            q75=jnp.percentile(fit, 75.0),
            best_ever=es.best_fitness,
            best_final_distance=summary.final_distance[i].mean(),
            best_reached=summary.reached[i].mean(),
            reached=summary.reached.mean(),
            fallen=summary.fallen.mean(),
            unstable=summary.unstable.sum(),
            best_genome=asked[i],
        )
        return es, m

    def _block(self, mx, es: EvolveState, n_total) -> tuple[EvolveState, GenMetrics]:
        # jitted so that skip's eval_shape reuses the branch's trace (tracing is most of a warm start)
        generation = jax.jit(self._generation)

        def one(es, _):
            def skip(es):
                _, m = jax.eval_shape(generation, mx, es)
                return es, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), m)

            return jax.lax.cond(es.generation < n_total, lambda e: generation(mx, e), skip, es)

        es, m = jax.lax.scan(one, es, None, length=self.cfg.ga.generations_per_call)
        if self.replicated is not None:
            # the state leaves as it came (replicated), so the next call needs no other compile
            # and the metrics too: every process reads them (``quadstep.distributed``)
            es, m = jax.lax.with_sharding_constraint((es, m), self.replicated)
        return es, m
