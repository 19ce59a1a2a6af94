"""The native training engine: the NumPy controller is the JAX one, its episodes are the
judge's native episodes, and it trains through the same jitted generation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.core import ann, controller, cpg, evolve, native, native_rollout, rollout


def _batch(world, cfg, p, k, seed=0):
    genomes = np.asarray(ann.sample(cfg.ann, jax.random.key(seed), p))
    starts = jax.tree.map(np.asarray, evolve.run_starts(world, cfg, seed, "training", 0))
    return genomes, jax.tree.map(lambda a: a[:k], starts)


def test_the_numpy_controller_step_is_the_jax_one(tiny_world, tiny_cfg):
    """controller.step with xp=numpy on a (P, K) batch = the vmapped JAX step, to float32 rounding."""
    p, k = 3, 2
    genomes, starts = _batch(tiny_world, tiny_cfg, p, k)
    rng = np.random.default_rng(0)
    sd = rng.normal(size=(p, k, tiny_world.model.nsensordata)).astype(np.float32)
    x = np.broadcast_to(starts.cpg.x, (p, k, 8, 2)).copy()
    v = rng.normal(scale=0.1, size=(p, k, 8, 2)).astype(np.float32)

    obs = controller.observe(tiny_world, sd)
    s_np, ctrl_np, out_np = controller.step(
        tiny_world,
        tiny_cfg.ann,
        tiny_cfg.cpg,
        ann.batched(tiny_cfg.ann, genomes),
        cpg.CPGState(x, v),
        obs,
        np,
    )

    def one(g, sd, x, v):
        o = controller.observe(tiny_world, sd)
        return controller.step(
            tiny_world, tiny_cfg.ann, tiny_cfg.cpg, ann.unflatten(tiny_cfg.ann, g), cpg.CPGState(x, v), o
        )

    per_start = jax.vmap(one, in_axes=(None, 0, 0, 0))
    s_j, ctrl_j, out_j = jax.vmap(per_start)(jnp.asarray(genomes), sd, x, v)
    for a, b in ((ctrl_np, ctrl_j), (out_np, out_j), (s_np.x, s_j.x), (s_np.v, s_j.v)):
        assert a.dtype == np.float32 and a.shape == b.shape
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def episodes(tiny_world, tiny_cfg):
    """(NumPy engine summary, judge's native summary), both (P, K), of the same episodes."""
    p, k = 4, 2
    genomes, starts = _batch(tiny_world, tiny_cfg, p, k, seed=1)
    fast = native_rollout.NativeRollout(tiny_world, tiny_cfg, p, k).run(genomes, starts)
    flat_g, flat_s = rollout.pair_up(genomes, starts, xp=np)
    judge, _ = native.Native(tiny_world, tiny_cfg, p * k).run(flat_g, flat_s)
    return fast, rollout.unpair(judge, p, k), (p, k)


def test_the_numpy_engine_runs_the_judges_native_episodes(episodes):
    """Same float64 physics and rules; the controllers differ only in float32 rounding."""
    fast, judge, shape = episodes
    assert fast.fitness.shape == shape and fast.fitness.dtype == np.float32
    np.testing.assert_allclose(fast.fitness, judge.fitness, rtol=2e-3)
    np.testing.assert_allclose(fast.final_distance, judge.final_distance, atol=2e-3)
    for f in ("reached", "fallen", "unstable"):
        np.testing.assert_array_equal(getattr(fast, f), getattr(judge, f), err_msg=f)
    assert (fast.foot_on_step == -1).all()  # contacts are not read in training


def test_a_native_generation_is_layout_free_and_repeatable(tiny_world, tiny_cfg):
    """One genome's episodes score the same alone as in a population (the engine's re-run
    gap is 0), and the same again on a second run of the batch."""
    p, k = 4, 2
    genomes, starts = _batch(tiny_world, tiny_cfg, p, k, seed=2)
    eng = native_rollout.NativeRollout(tiny_world, tiny_cfg, p, k)
    a, b = eng.run(genomes, starts), eng.run(genomes, starts)
    np.testing.assert_array_equal(a.fitness, b.fitness)
    alone = native_rollout.NativeRollout(tiny_world, tiny_cfg, 1, k).run(genomes[2:3], starts)
    np.testing.assert_array_equal(alone.fitness[0], a.fitness[2])
    assert set(eng.timing) == {"controller", "physics", "host"}


def test_the_evolver_trains_with_the_native_engine(tiny_world, tiny_cfg):
    """The jitted generation with the native episodes: the same keys and GA, and its
    population's fitness is the engine's own score of the asked genomes."""
    ev = evolve.Evolver(tiny_world, tiny_cfg, seed=0, engine="native")
    assert ev.engine == "native"
    from quadstep._mjx import mjx

    mx = mjx.put_model(tiny_world.model)
    state, m = ev.block(mx, ev.init(), np.int32(2))
    assert int(state.generation) == 2 and np.isfinite(np.asarray(m.best)).all()
    # generation 0 scores the prior sample: the same numbers as the engine called directly
    genomes = np.asarray(ev.init().strategy.population)
    starts = jax.tree.map(np.asarray, ev.starts(0))
    direct = native_rollout.make(tiny_world, tiny_cfg, *genomes.shape[:1], tiny_cfg.rollout.n_starts)
    fit = rollout.aggregate(tiny_cfg, jnp.asarray(direct.run(genomes, starts).fitness))
    assert float(m.best[0]) == float(jnp.max(fit))


def test_an_unknown_engine_is_refused():
    with pytest.raises(ValueError, match="rollout.engine='warp'"):
        rollout.RolloutConfig(engine="warp").check()
    assert rollout.resolve_engine("auto") == "native"  # these tests run on a CPU


def test_stepping_only_running_episodes_changes_no_summary(tiny_world, tiny_cfg):
    """freeze=True (the default) skips the physics of fallen or arrived episodes: the same
    summary, bit for bit, as stepping every episode to the end, for fewer episode-steps.
    (A low tilt limit makes most of these random genomes fall early.)"""
    from quadstep.core import config

    cfg = config.replace(tiny_cfg, {"fitness.tilt_limit_deg": 10.0, "rollout.episode_seconds": 2.0})
    p, k = 4, 2
    genomes, starts = _batch(tiny_world, cfg, p, k, seed=4)
    every = native_rollout.NativeRollout(tiny_world, cfg, p, k, freeze=False)
    running = native_rollout.NativeRollout(tiny_world, cfg, p, k)
    a, b = every.run(genomes, starts), running.run(genomes, starts)
    assert a.fallen.any()
    for f in rollout.Summary._fields:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert every.stepped == p * k * rollout.n_steps(cfg) > running.stepped
