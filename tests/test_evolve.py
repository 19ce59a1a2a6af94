"""A GA generation: one compiled call, deterministic to the bit, improving."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.evolve import generation as evolve
from quadstep.evolve import strategies
from quadstep.model import rollout


def _run(ev, mx, rep, n_blocks):
    state = jax.device_put(ev.init(), rep)
    total = jnp.int32(ev.cfg.ga.generations)
    ms = []
    for _ in range(n_blocks):
        state, m = ev.block(mx, state, total)
        ms.append(jax.device_get(m))
    return state, jax.tree.map(lambda *x: np.concatenate(x), *ms)


@pytest.fixture(scope="module")
def two_runs(tiny_evolver):
    ev, mx, rep = tiny_evolver
    return _run(ev, mx, rep, 2), _run(ev, mx, rep, 2)


def test_generation_is_bit_for_bit_deterministic(two_runs):
    (s1, m1), (s2, m2) = two_runs
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s2), strict=False):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(m1, m2, strict=False):
        np.testing.assert_array_equal(a, b)


def test_metrics_are_finite_and_generations_count_up(two_runs):
    (s, m), _ = two_runs
    np.testing.assert_array_equal(m.generation, np.arange(4))
    assert int(s.generation) == 4
    for f in ("best", "mean", "std", "best_ever"):
        assert np.isfinite(getattr(m, f)).all()
    # the best-so-far is the running maximum of the generations' bests (never lost), and
    # the state's best genome is the one the metrics logged for that generation
    np.testing.assert_array_equal(m.best_ever, np.maximum.accumulate(m.best))
    g = int(s.best_generation)
    assert m.best[g] == float(s.best_fitness) and m.best[:g].max(initial=-np.inf) < m.best[g]
    np.testing.assert_array_equal(m.best_genome[g], np.asarray(s.best_genome))


def test_best_genome_reproduces_its_recorded_fitness(two_runs, tiny_world, tiny_cfg):
    """Re-running the best genome in its generation's batch layout gives the same E."""
    (s, _), _ = two_runs
    ev = evolve.Evolver(tiny_world, tiny_cfg, seed=0)
    from quadstep._mjx import mjx

    mx = mjx.put_model(tiny_world.model)
    pop = jnp.tile(jnp.asarray(np.asarray(s.best_genome))[None], (tiny_cfg.ga.population, 1))
    summ = jax.jit(ev.evaluate)(mx, pop, ev.starts(int(s.best_generation)))
    fit = rollout.aggregate(tiny_cfg, summ.fitness)
    np.testing.assert_allclose(np.asarray(fit), float(s.best_fitness), rtol=1e-5)


def test_blocks_past_the_last_generation_are_skipped(tiny_evolver):
    ev, mx, rep = tiny_evolver
    state = jax.device_put(ev.init(), rep)
    state, m = ev.block(mx, state, jnp.int32(1))  # 2 generations per call, 1 wanted
    assert int(state.generation) == 1
    state2, _ = ev.block(mx, state, jnp.int32(1))
    assert int(state2.generation) == 1


def test_elitist_ga_keeps_its_elites_unchanged():
    import evosax  # noqa: F401

    s = strategies.ElitistGA(10, jnp.zeros(5), num_elites=3, tournament_size=2)
    p = s.default_params
    pop = jnp.arange(50.0).reshape(10, 5)
    fit = jnp.arange(10.0)[::-1]  # minimised: the last rows are best
    state = s.init(jax.random.key(0), pop, fit, p)
    new, _ = s.ask(jax.random.key(1), state, p)
    np.testing.assert_array_equal(new[:3], pop[jnp.array([9, 8, 7])])
    assert not np.allclose(new[3:], pop[3:])


def test_averaging_ga_ranks_its_elites_by_the_mean_of_their_scores():
    """Each generation tells new scores; an elite carried from earlier generations is ranked
    by the mean of all of them, a child by its one score: a good genome with one bad draw
    stays an elite where ElitistGA drops it for a child with one lucky one."""
    p = strategies.ElitistGA(6, jnp.zeros(2), num_elites=2, tournament_size=2).default_params
    pop = jnp.arange(12.0).reshape(6, 2)
    gen0 = jnp.array([-10.0, -9, -1, -1, -1, -1])  # minimised: rows 0 and 1 are the best
    gen1 = jnp.array([-4.0, -9, -1, -5, -1, -1])  # row 0 draws badly, child row 3 is lucky
    elites = {}
    for cls in (strategies.ElitistGA, strategies.AveragingGA):
        s = cls(6, jnp.zeros(2), num_elites=2, tournament_size=2)
        state = s.init(jax.random.key(0), pop, jnp.full(6, jnp.inf), p)
        state = s.tell(jax.random.key(1), pop, gen0, state, p)[0]  # generation 0: the sample
        first, state = s.ask(jax.random.key(2), state, p)
        np.testing.assert_array_equal(first[:2], pop[:2])
        state = s.tell(jax.random.key(3), first, gen1, state, p)[0]
        asked, state = s.ask(jax.random.key(4), state, p)
        elites[cls] = first, asked[:2]
    first, kept = elites[strategies.ElitistGA]
    np.testing.assert_array_equal(kept, first[jnp.array([1, 3])])
    first, kept = elites[strategies.AveragingGA]
    np.testing.assert_array_equal(kept, first[jnp.array([1, 0])])  # means -9 and -7
    np.testing.assert_array_equal(state.evaluations, [2, 2, 0, 0, 0, 0])  # carried: the elites'
    state = s.tell(jax.random.key(5), asked, jnp.array([-1.0, -10, -1, -1, -1, -1]), state, p)[0]
    np.testing.assert_allclose(state.fitness, [-19 / 3, -8, -1, -1, -1, -1], rtol=1e-6)
    np.testing.assert_array_equal(state.evaluations, [3, 3, 1, 1, 1, 1])


def test_unknown_strategy_suggests_the_nearest():
    with pytest.raises(ValueError, match="Did you mean 'elitist_ga'"):
        strategies.make_strategy(strategies.GAConfig(strategy="elitist-ga"), 400)


class NoSelectionGA(strategies.ElitistGA):
    """ElitistGA told a shuffled fitness: the same elites, tournaments, crossover and
    mutation, but which genomes pass on is chance.  The control for evolution."""

    def _tell(self, key, population, fitness, state, params):
        return state.replace(population=population, fitness=jax.random.permutation(key, fitness))


GENERATIONS = 20
"""Generations of the evolution test (tiny_cfg's shapes: 8 genomes, 2 starts, 1 s).

1 s episodes barely leave the start (E ~ 9.1-9.8, most of it earned by where the
creature starts), so one generation's signal is small against its noise, and 20 is
the fewest generations at which both checks held for every seed tried.  Measured on
a host-side replica of the generation loop (unsharded), seeds 0-7: the final best
genome beat generation 0's best from the same fixed starts in 8 of 8 seeds at 20
generations (7 of 8 at 16, 6 of 8 at 10); the final population's mean beat
generation 0's and the no-selection control's in 8 of 8 seeds at 10, 16 and 20
(margin over the control 0.14-1.14 in E at 20); the control's best-so-far, chosen by
its scores, beat selection's best in 2 of 8 (3 of 8 at 10): a maximum of 160 noisy
scores is luck, which is why the control is judged by its population.  This run
(seed 0, sharded): best 9.52 -> 9.77, population mean 9.48 -> 9.89, control 9.52."""


@pytest.fixture(scope="module")
def with_and_without_selection(tiny_evolver, tiny_world, tiny_cfg, shardings):
    """GENERATIONS of seed 0 by the product's Evolver, and by the same Evolver whose GA
    ignores the fitness: ((state, metrics), (state, metrics)), and the generation-0 state."""
    ev, mx, rep = tiny_evolver
    batch, _ = shardings
    ctrl = evolve.Evolver(tiny_world, tiny_cfg, seed=0, sharding=batch, replicated=rep)
    ga = tiny_cfg.ga
    ctrl.strategy = NoSelectionGA(ga.population, jnp.zeros(tiny_cfg.ann.n_genes), ga.elites, ga.tournament)
    n_blocks = GENERATIONS // tiny_cfg.ga.generations_per_call
    runs = []
    for e in (ev, ctrl):
        state = jax.device_put(e.init(), rep)
        ms = []
        for _ in range(n_blocks):
            state, m = e.block(mx, state, jnp.int32(GENERATIONS))
            ms.append(jax.device_get(m))
        runs.append((state, jax.tree.map(lambda *x: np.concatenate(x), *ms)))
    return runs[0], runs[1], ev.init()


def test_evolution_beats_generation_0_and_a_run_without_selection(
    with_and_without_selection, tiny_mjx, tiny_world, tiny_cfg
):
    """Evolution, not luck: every genome is scored again from the same 8 fixed starts
    (from keys of their own, not the run's), mean E."""
    (sel, m_sel), (ctrl, _), gen0 = with_and_without_selection
    assert int(sel.generation) == int(ctrl.generation) == GENERATIONS
    fixed = [
        rollout.sample_starts(tiny_world, tiny_cfg, jax.random.key(k), tiny_mjx.starts) for k in (101, 202)
    ]

    def score(genomes):
        ev = tiny_mjx.evaluate
        return np.array([np.mean([ev(np.asarray(g), s).summary.fitness for s in fixed]) for g in genomes])

    # the best genome at the end beats generation 0's best, from the same starts
    first_best, final_best = score([m_sel.best_genome[0], sel.best_genome])
    print(f"E from the fixed starts: best {first_best:.3f} -> {final_best:.3f}", end="; ")
    assert final_best > first_best, (final_best, first_best)
    # the population as a whole moved: its mean beats generation 0's, and the mean of
    # the population bred for as long without selection
    pop0 = score(np.asarray(gen0.strategy.population)).mean()
    pop_sel = score(np.asarray(sel.strategy.population)).mean()
    pop_ctrl = score(np.asarray(ctrl.strategy.population)).mean()
    print(f"population mean {pop0:.3f} -> {pop_sel:.3f}, without selection {pop_ctrl:.3f}")
    assert pop_sel > pop0, (pop_sel, pop0)
    assert pop_sel > pop_ctrl, (pop_sel, pop_ctrl)
    # the control did breed (the same operators), it only did not choose
    assert not np.allclose(np.asarray(ctrl.strategy.population), np.asarray(gen0.strategy.population))
