"""A GA generation: one compiled call, deterministic to the bit, improving."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.core import config, evolve, rollout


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
    assert np.all(np.diff(m.best_ever) >= 0), "the best genome must never be lost"
    assert np.all(m.best <= m.best_ever)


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

    s = evolve.ElitistGA(10, jnp.zeros(5), num_elites=3, tournament_size=2)
    p = s.default_params
    pop = jnp.arange(50.0).reshape(10, 5)
    fit = jnp.arange(10.0)[::-1]  # minimised: the last rows are best
    state = s.init(jax.random.key(0), pop, fit, p)
    new, _ = s.ask(jax.random.key(1), state, p)
    np.testing.assert_array_equal(new[:3], pop[jnp.array([9, 8, 7])])
    assert not np.allclose(new[3:], pop[3:])


def test_unknown_strategy_suggests_the_nearest():
    with pytest.raises(ValueError, match="Did you mean 'elitist_ga'"):
        evolve.make_strategy(evolve.GAConfig(strategy="elitist-ga"), 400)


def test_a_tiny_run_raises_the_best_fitness(tiny_world, shardings):
    """Evolution, not luck: the best of the last generations beats generation 0's best."""
    cfg = config.replace(
        config.default_config(),
        {
            "ga.population": 24,
            "ga.generations": 8,
            "ga.generations_per_call": 4,
            "ga.elites": 4,
            "ga.mutation_std": 0.1,
            "rollout.n_starts": 2,
            "rollout.episode_seconds": 3.0,
            # 3 s episodes never reach the goal; with the default "min" the worst of two
            # starts moves too little in 8 generations of 24 for a 5% margin
            "rollout.aggregate": "mean",
        },
    )
    batch, rep = shardings
    ev = evolve.Evolver(tiny_world, cfg, seed=1, sharding=batch, replicated=rep)
    from quadstep._mjx import mjx

    mx = jax.device_put(mjx.put_model(tiny_world.model), rep)
    s, m = _run(ev, mx, rep, 2)
    # a later generation found a genome that beat generation 0's best on its own starts
    # (3 s episodes barely leave the start: the margin is small; the 10-seed reproduction
    # in docs/results.md shows the real rise, the population mean E 72-88 -> 194-237 over 90 generations)
    assert m.best_ever[-1] > m.best[0], m.best
    assert int(s.best_generation) > 0, int(s.best_generation)
