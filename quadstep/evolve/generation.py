"""Evolution: a GA generation as one compiled function, and the run's keys and start sets.

A generation is ask -> evaluate (population x K starts, on the run's engine) -> tell,
jitted; ``Evolver.block`` scans it over several generations per call, and the host logs
between calls (the purejaxrl shape).  Every key is derived from the run's seed:
generation g uses ``fold_in(train_key, g)`` split into named subkeys (ask, starts, tell),
so any generation can be re-run on its own, and a run resumed at generation g continues
exactly as it would have.  The strategies: ``quadstep.evolve.strategies``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from evosax.algorithms.population_based.base import PopulationBasedAlgorithm

from quadstep import _mjx, devices, engines
from quadstep.evolve.strategies import make_strategy
from quadstep.model import ann, rollout

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World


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


def shardings(engine: str, n_devices: int | None = None) -> tuple[Any, Any]:
    """``devices.batch_shardings`` for an engine's generation: the native engine runs on
    one JAX device per process (its batch uses every core), MJX over ``n_devices`` per
    process (None: all)."""
    return devices.batch_shardings(1 if engines.resolve(engine) == "native" else n_devices)


class Evolver:
    """Builds the jitted pieces of a run for one world and config.

    engine: "mjx" or "native" (``engines.resolve``); ``native`` is then its
    ``NativeEngine`` (None with MJX). sharding: MJX splits the population x starts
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
        self.keys = rollout.run_keys(seed)
        self.strategy, self.params = make_strategy(cfg.ga, cfg.ann.n_genes)
        self.population_based = isinstance(self.strategy, PopulationBasedAlgorithm)
        self.engine = engines.resolve(engine)
        self.evaluate, self.native = engines.generation(world, cfg, self.engine, sharding)
        self.block = jax.jit(self._block)
        self._init_jit = jax.jit(self._init)  # one call, not dozens of op-by-op compiles
        self._init_from_jit = jax.jit(self._init_from)

    def mesh_devices(self) -> list[Any]:
        """The devices the generation is split over, in mesh order ([] for one device)."""
        return [] if self.sharding is None else list(self.sharding.mesh.devices.flat)

    def model(self) -> Any:
        """The mjx.Model ``block`` takes, placed like the state (None for the native engine,
        whose batch holds its own model)."""
        if self.engine == "native":
            return None
        mx = _mjx.put_model(self.world.model)
        if self.replicated is None:
            return mx
        if jax.process_count() > 1:  # placed from the host: CPU backends cannot send across processes
            mx = jax.device_get(mx)
        return jax.device_put(mx, self.replicated)

    def init(self, start: Any = None) -> EvolveState:
        """Generation 0's state: the prior sample (its first genome the prior mean), the
        strategy initialised on it; or, for a warm start (``quadstep.runs.warm``), from
        ``start``: a population (P, G), or one genome (G,) that a population-based strategy
        takes with P - 1 copies of it mutated by ``ga.mutation_std`` and an ES as its mean."""
        if start is None:
            return self._init_jit()
        return self._init_from_jit(jnp.asarray(start, jnp.float32))

    def _init(self) -> EvolveState:
        cfg = self.cfg
        k_sample, k_state = jax.random.split(self.keys.init)
        genomes = ann.sample(cfg.ann, k_sample, cfg.ga.population)
        genomes = genomes.at[0].set(ann.prior_mean(cfg.ann))
        return self._initial(k_state, genomes, ann.prior_mean(cfg.ann))

    def _init_from(self, start: jax.Array) -> EvolveState:
        cfg = self.cfg
        k_sample, k_state = jax.random.split(self.keys.init)
        if start.ndim == 2:
            return self._initial(k_state, start, start[0])
        noise = cfg.ga.mutation_std * jax.random.normal(k_sample, (cfg.ga.population, cfg.ann.n_genes))
        genomes = (start[None] + noise).at[0].set(start)
        return self._initial(k_state, genomes, start)

    def _initial(self, k_state: jax.Array, genomes: jax.Array, mean: jax.Array) -> EvolveState:
        """The strategy initialised on genomes (P, G) (population-based) or mean (G,) (an ES)."""
        cfg = self.cfg
        if self.population_based:
            inf = jnp.full((cfg.ga.population,), jnp.inf)
            sstate = self.strategy.init(k_state, genomes, inf, self.params)
        else:
            sstate = self.strategy.init(k_state, mean, self.params)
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
        return rollout.run_starts(self.world, self.cfg, self.keys, "training", generation)

    def _generation(
        self, mx, es: EvolveState, keys: rollout.Keys | None = None, params: Any = None, evaluate: Any = None
    ) -> tuple[EvolveState, GenMetrics]:
        # keys, params, evaluate: the run's own by default; ``quadstep.evolve.sweep`` passes each
        # run's keys and strategy params as vmapped arrays, and an evaluate for all runs at once
        keys = self.keys if keys is None else keys
        params = self.params if params is None else params
        evaluate = self.evaluate if evaluate is None else evaluate
        k_ask, _, k_tell = rollout.generation_keys(keys, es.generation)
        asked, sstate = self.strategy.ask(k_ask, es.strategy, params)
        if self.population_based:
            # generation 0 scores the prior sample that init() stored
            asked = jnp.where(es.generation == 0, es.strategy.population, asked)
        summary = evaluate(
            mx, asked, rollout.run_starts(self.world, self.cfg, keys, "training", es.generation)
        )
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

        es, m = jax.lax.scan(one, es, None, length=self.cfg.ga.block)
        if self.replicated is not None:
            # the state leaves as it came (replicated), so the next call needs no other compile
            # and the metrics too: every process reads them (``quadstep.distributed``)
            es, m = jax.lax.with_sharding_constraint((es, m), self.replicated)
        return es, m
