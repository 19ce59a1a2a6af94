"""Eq (9) and its pole."""

import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.core import fitness

CFG = fitness.FitnessConfig()


def test_hand_computed_values():
    # D = 1.6 m = 16 units, facing the goal: 1 / (16 - 1)
    assert float(fitness.step_reward(CFG, jnp.float32(1.6), jnp.float32(1.0))) == pytest.approx(1 / 15)
    # D = 0.5 m, goal straight behind: 1 / (5 + 1)
    assert float(fitness.step_reward(CFG, jnp.float32(0.5), jnp.float32(-1.0))) == pytest.approx(1 / 6)
    # D = 1 m, goal to the side: 1 / 10
    assert float(fitness.step_reward(CFG, jnp.float32(1.0), jnp.float32(0.0))) == pytest.approx(0.1)


def test_finite_and_capped_at_and_past_the_pole():
    d = jnp.linspace(0.0, 0.2, 2001)
    for cos_a in (1.0, 0.99999, 0.5):
        r = fitness.step_reward(CFG, d, jnp.full_like(d, cos_a))
        assert bool(jnp.isfinite(r).all())
        assert float(r.max()) <= CFG.cap + 1e-6
        assert float(r.min()) > 0
    # exactly on the pole: D/unit == cos A
    assert float(fitness.step_reward(CFG, jnp.float32(0.1), jnp.float32(1.0))) == CFG.cap


def test_cap_is_met_exactly_on_the_goal_radius_boundary_facing_it():
    assert float(fitness.step_reward(CFG, jnp.float32(0.15), jnp.float32(1.0))) == pytest.approx(CFG.cap)


def test_heading_cos():
    h = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]])
    g = jnp.array([[2.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(fitness.heading_cos(h, g), [1.0, 0.0, -1.0, 1.0], atol=1e-6)


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"min_denominator": 0.0}, "pole"),
        ({"distance_unit": -1.0}, "distance_unit"),
        ({"at_goal": "stop"}, "at_goal"),
    ],
)
def test_bad_fitness_config_is_rejected(kw, msg):
    with pytest.raises(ValueError, match=msg):
        fitness.FitnessConfig(**kw).check()
