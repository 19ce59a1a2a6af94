"""The population sharded over 2 virtual CPU devices gives the same generation as one device."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep._mjx import mjx
from quadstep.evolve import generation as evolve


def _two_blocks(ev, mx, put):
    state = put(ev.init())
    total = jnp.int32(ev.cfg.ga.generations)
    out = []
    for _ in range(2):
        state, m = ev.block(mx, state, total)
        out.append(jax.device_get(m))
    return jax.device_get(state), jax.tree.map(lambda *x: np.concatenate(x), *out)


@pytest.fixture(scope="module")
def sharded_and_single(tiny_evolver, tiny_world, tiny_cfg):
    ev, mx, rep = tiny_evolver
    sharded = _two_blocks(ev, mx, lambda x: jax.device_put(x, rep))
    one = evolve.Evolver(tiny_world, tiny_cfg, seed=0)
    single = _two_blocks(one, mjx.put_model(tiny_world.model), lambda x: x)
    return sharded, single, ev


def test_the_tests_run_on_two_devices(tiny_evolver):
    ev, mx, rep = tiny_evolver
    assert jax.device_count() == 2, "conftest sets XLA's host device count to 2"
    assert rep is not None and rep.mesh.size == 2
    assert len(mx.opt.timestep.sharding.device_set) == 2, "the model is replicated on both devices"


def test_sharded_generations_equal_one_device(sharded_and_single):
    (s2, m2), (s1, m1), _ = sharded_and_single
    np.testing.assert_array_equal(m2.generation, m1.generation)
    # Not bit-equal: XLA compiles the episode for a batch of P*K/2 on each device
    # and P*K on one, and float32 sums of another vector width round differently
    # (~1e-7 relative per step); a gait amplifies that over 1500 steps of contact
    # physics to ~1e-4 in a fitness.  What must not change is what evolution
    # does with them: the same genomes selected, checked below bit for bit.
    for f in ("best", "mean", "best_ever", "best_final_distance"):
        np.testing.assert_allclose(getattr(m2, f), getattr(m1, f), rtol=2e-3, err_msg=f)
    # the spread of 8 genomes' scores moves with any one of them: compare it on the scale of the scores
    np.testing.assert_allclose(m2.std, m1.std, atol=2e-3 * float(np.abs(m1.mean).max()), err_msg="std")
    for f in ("best_reached", "reached", "fallen", "unstable"):
        np.testing.assert_array_equal(getattr(m2, f), getattr(m1, f), err_msg=f)
    np.testing.assert_allclose(np.asarray(s2.best_genome), np.asarray(s1.best_genome), rtol=1e-6)
    assert int(s2.best_generation) == int(s1.best_generation)
