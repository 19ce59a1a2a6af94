"""The success criterion and the climbing order, on constructed trajectories."""

import numpy as np
import pytest

from quadstep.core import success

STEP_X, R_FOOT, GOAL = 0.6, 0.02, np.array([1.2, 0.0])
KW = dict(goal_xy=GOAL, goal_radius=0.25, step_x=STEP_X, foot_radius=R_FOOT, min_up_z=0.5)


def walk(x_end: float, t: int = 200, y: float = 0.0):
    """(pos (T, 3), up_z (T,), foot_x (T, 4)): a torso walking straight and upright from
    x=0 to x_end, front feet 0.15 m ahead of it, hind feet 0.15 m behind."""
    x = np.linspace(0.0, x_end, t)
    pos = np.stack([x, np.full(t, y), np.full(t, 0.2)], axis=1)
    foot_x = x[:, None] + np.array([0.15, 0.15, -0.15, -0.15])
    return pos, np.ones(t), foot_x


def test_walking_over_the_step_to_the_goal_succeeds():
    pos, up, foot_x = walk(1.1)
    assert success.success_from_trajectory(pos, up, foot_x, **KW)


def test_stopping_short_of_the_goal_fails():
    pos, up, foot_x = walk(0.9)  # 0.3 m from the goal, radius 0.25
    assert not success.success_from_trajectory(pos, up, foot_x, **KW)


def test_the_goal_must_be_reached_with_every_foot_past_the_step():
    pos, up, foot_x = walk(1.1)
    foot_x[:, 3] = np.minimum(foot_x[:, 3], STEP_X)  # the right hind foot never leaves the face
    assert not success.success_from_trajectory(pos, up, foot_x, **KW)
    # a foot that crosses only after the torso reached the goal does not count either
    t_goal = int(np.nonzero(np.linalg.norm(pos[:, :2] - GOAL, axis=1) < 0.25)[0][0])
    foot_x[t_goal + 5 :, 3] = STEP_X + 0.1
    assert not success.success_from_trajectory(pos, up, foot_x, **KW)


def test_falling_before_the_goal_fails_but_tipping_after_it_does_not():
    pos, up, foot_x = walk(1.1)
    t_goal = int(np.nonzero(np.linalg.norm(pos[:, :2] - GOAL, axis=1) < 0.25)[0][0])
    fell = up.copy()
    fell[t_goal - 10] = 0.2  # tilted ~78 degrees on the way
    assert not success.success_from_trajectory(pos, fell, foot_x, **KW)
    after = up.copy()
    after[t_goal + 10 :] = -1.0  # upside down once the episode was over
    assert success.success_from_trajectory(pos, after, foot_x, **KW)


def test_reaching_the_goal_sideways_counts_within_the_radius_only():
    pos, up, foot_x = walk(1.2, y=0.2)
    assert success.success_from_trajectory(pos, up, foot_x, **KW)
    pos, up, foot_x = walk(1.2, y=0.3)
    assert not success.success_from_trajectory(pos, up, foot_x, **KW)


def contacts(first: dict[int, int], t: int = 100) -> np.ndarray:
    c = np.zeros((t, 4), bool)
    for foot, step in first.items():
        c[step : step + 7, foot] = True  # each stance on the step lasts a few steps
        c[step + 20 :: 30, foot] = True  # and later ones come back
    return c


def test_climb_order_follows_the_first_contacts():
    # the paper's order: right front, left front, right hind, left hind
    c = contacts({1: 10, 0: 22, 3: 40, 2: 51})
    assert success.climb_order(c) == ("FR", "FL", "HR", "HL")


def test_climb_order_leaves_out_legs_that_never_climbed_and_breaks_ties_by_leg():
    c = contacts({2: 30, 0: 30})
    assert success.climb_order(c) == ("FL", "HL")
    assert success.climb_order(np.zeros((50, 4), bool)) == ()


def test_order_from_first_steps_matches_climb_order():
    c = contacts({3: 5, 1: 9, 0: 60, 2: 61})
    first = np.where(c.any(0), c.argmax(0), -1)
    assert success.order_from_first_steps(first) == success.climb_order(c) == ("HR", "FR", "FL", "HL")
    assert success.order_from_first_steps(np.array([-1, 4, -1, 2])) == ("HR", "FR")


@pytest.mark.parametrize("bad", [np.zeros((10, 3), bool), np.zeros(10, bool)])
def test_climb_order_refuses_a_wrong_shape(bad):
    with pytest.raises(ValueError, match=r"\(T, 4\)"):
        success.climb_order(bad)


def test_episode_success_needs_all_four_conditions():
    class S:
        reached = np.array([True, True, True, True, False])
        crossed = np.array([True, False, True, True, True])
        fallen = np.array([False, False, True, False, False])
        unstable = np.array([False, False, False, True, False])

    np.testing.assert_array_equal(success.episode_success(S), [True, False, False, False, False])
