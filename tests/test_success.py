"""The success criterion and the climbing order, as the product computes them.

The episodes themselves (reached, crossed, falls and blow-ups before and after the
goal, the climbing order from ``foot_on_step``) are driven through the product's
``rollout.EpisodeRules`` in ``tests/test_rules.py``; here the two functions that read
its Summary are checked on their own.
"""

import numpy as np
import pytest

from quadstep.model import success


def test_order_from_first_steps_sorts_the_legs_by_first_touch():
    # the paper's order: right front, left front, right hind, left hind
    assert success.order_from_first_steps(np.array([22, 10, 51, 40])) == ("FR", "FL", "HR", "HL")
    assert success.order_from_first_steps(np.array([60, 9, 61, 5])) == ("HR", "FR", "FL", "HL")


def test_order_from_first_steps_leaves_out_legs_that_never_climbed_and_breaks_ties_by_leg():
    assert success.order_from_first_steps(np.array([30, -1, 30, -1])) == ("FL", "HL")
    assert success.order_from_first_steps(np.array([-1, 4, -1, 2])) == ("HR", "FR")
    assert success.order_from_first_steps(np.full(4, -1)) == ()
    # a Summary's foot_on_step of one episode may come as (1, 4)
    assert success.order_from_first_steps(np.array([[3, 2, 1, 0]])) == ("HR", "HL", "FR", "FL")


@pytest.mark.parametrize("bad", [np.zeros(3, int), np.zeros((2, 4), int)])
def test_order_from_first_steps_refuses_anything_but_one_index_per_foot(bad):
    with pytest.raises(ValueError, match=r"one step index per foot \(4,\)"):
        success.order_from_first_steps(bad)


def test_episode_success_needs_all_four_conditions():
    class S:
        reached = np.array([True, True, True, True, False])
        crossed = np.array([True, False, True, True, True])
        fallen = np.array([False, False, True, False, False])
        unstable = np.array([False, False, False, True, False])

    np.testing.assert_array_equal(success.episode_success(S), [True, False, False, False, False])


def test_episode_success_keeps_the_leading_shape():
    shape = (3, 2)
    s = type("S", (), {f: np.ones(shape, bool) for f in ("reached", "crossed")})
    s.fallen = s.unstable = np.zeros(shape, bool)
    assert success.episode_success(s).shape == shape and success.episode_success(s).all()


def test_the_larger_held_out_set_is_its_own_starts_judged_in_both_engines(tiny_run):
    """``success.robust_starts``: starts of their own (not the held-out ones), the champion
    run from them in MJX and natively (the figures summary.json and the reproduction's table show)."""
    import quadstep as qs
    from quadstep.model import rollout
    from quadstep.runs import judgement

    run = qs.load(tiny_run[0])
    cfg = run.cfg.replace(**{"success.robust_starts": 4})
    robust = rollout.run_starts(run.world, cfg, run.seed, "robust")
    held = rollout.run_starts(run.world, cfg, run.seed, "heldout")
    assert robust.qpos.shape[0] == 4 and not np.allclose(robust.qpos, held.qpos)
    fig = judgement.robust_figures(run.world, cfg, run.seed, run.best_genome, run.engine("mjx"))
    assert fig["starts"] == 4 and 0 <= fig["success_mjx"] <= 1 and 0 <= fig["success_native"] <= 1
    assert fig["succeeded"] == (min(fig["success_mjx"], fig["success_native"]) >= cfg.success.rate)
