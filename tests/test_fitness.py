"""Eq (9) and its pole."""

import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.model import fitness
from quadstep.model.world import WorldConfig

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


def test_the_clamp_binds_only_within_0_15_m_facing_the_goal_inside_the_goal_radius():
    """D/unit - cos A = 0.5 at D = 0.15 m facing the goal: the cap; farther out eq (9) itself."""
    facing = jnp.float32(1.0)
    assert float(fitness.step_reward(CFG, jnp.float32(0.15), facing)) == pytest.approx(CFG.cap)
    assert float(fitness.step_reward(CFG, jnp.float32(0.16), facing)) == pytest.approx(1 / 0.6)
    assert float(fitness.step_reward(CFG, jnp.float32(0.16), facing)) < CFG.cap
    # on the goal radius (0.25 m) eq (9) pays 1 / (2.5 - 1); the cap from the arrival
    # on is the at_goal="end" rule's (tests/test_rules.py), not the clamp's
    radius = WorldConfig().goal_radius
    assert radius == 0.25
    assert float(fitness.step_reward(CFG, jnp.float32(radius), facing)) == pytest.approx(1 / 1.5)
    assert float(fitness.step_reward(CFG, jnp.float32(radius), jnp.float32(-1.0))) == pytest.approx(1 / 3.5)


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
