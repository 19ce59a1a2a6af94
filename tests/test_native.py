"""Native MuJoCo (float64, mujoco.batch) and MJX agree: the same physics, the same episode rules."""

import jax
import jax.numpy as jnp
import mujoco
import mujoco.batch
import numpy as np
import pytest

from quadstep._mjx import mjx
from quadstep.core import ann, native, rollout
from quadstep.core import world as world_mod

T_OPEN = 100


def _controls(model, n, steps, seed=0):
    """Smooth open-loop servo targets (n, steps, nu), inside the actuator ranges."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * model.opt.timestep
    phase = rng.uniform(0, 2 * np.pi, (n, 1, model.nu))
    lo, hi = model.actuator_ctrlrange.T
    return np.clip(0.6 * np.sin(2 * np.pi * t[None, :, None] + phase), lo, hi)


def _native_open_loop(model, qpos0, ctrl):
    b = mujoco.batch.Batch(model, len(qpos0), nthread=2)
    b.bind("qpos")[:] = qpos0
    spec = int(mujoco.mjtState.mjSTATE_CTRL)
    return b.rollout(ctrl.shape[1], control=ctrl, control_spec=spec, record=("qpos",))["qpos"]


def _mjx_open_loop(model, qpos0, ctrl):
    mx = mjx.put_model(model)

    def one(q0, c):
        def body(d, u):
            d = mjx.step(mx, d.replace(ctrl=u))
            return d, d.qpos

        return jax.lax.scan(body, mjx.make_data(mx).replace(qpos=q0), c)[1]

    f = jax.jit(jax.vmap(one))
    return np.asarray(f(jnp.asarray(qpos0, jnp.float32), jnp.asarray(ctrl, jnp.float32)))


def _torso_error(model, z0):
    """Max |torso position| difference (m) per step, MJX vs native, from the same states and controls."""
    qpos0 = np.tile(model.qpos0, (len(z0), 1))
    qpos0[:, 2] = z0
    ctrl = _controls(model, len(z0), T_OPEN)
    qn, qm = _native_open_loop(model, qpos0, ctrl), _mjx_open_loop(model, qpos0, ctrl)
    return np.abs(qn[..., :3] - qm[..., :3]).max(axis=2), np.abs(qn[..., 3:7] - qm[..., 3:7]).max(axis=2), qn


def test_same_physics_in_the_air_and_on_the_floor_with_the_training_solver(tiny_world):
    """Training settings (1 solver iteration): identical without contact; with contact the
    unconverged solvers differ, by < 1 cm over the first 20 steps (0.2 s)."""
    model = tiny_world.model
    high = 6.0  # falls 4.9 m in the 1 s: the feet never reach the floor
    pos_err, quat_err, qn = _torso_error(model, [high, high, model.qpos0[2], model.qpos0[2]])
    assert qn[:2, :, 2].min() > 1.0, "the contact-free case touched the floor"
    assert pos_err[:2].max() < 1e-5, pos_err[:2].max()
    assert quat_err[:2].max() < 1e-5, quat_err[:2].max()
    assert pos_err[2:, :20].max() < 1e-2, pos_err[2:, :20].max()


def test_same_physics_with_contact_once_the_solver_converges():
    """With 4 solver / 8 line-search iterations both engines converge: torso within 0.1 mm for 1 s."""
    w = world_mod.load(world_mod.WorldConfig(iterations=4, ls_iterations=8))
    pos_err, quat_err, qn = _torso_error(w.model, [w.model.qpos0[2]] * 2)
    assert qn[:, :, 2].min() < w.model.qpos0[2] - 0.01, "the feet should have loaded the floor"
    assert pos_err.max() < 1e-4, pos_err.max()
    assert quat_err.max() < 1e-4, quat_err.max()


@pytest.fixture(scope="module")
def starts(tiny_world, tiny_cfg):
    """3 random starts and one upside down (fallen from step 0)."""
    s = rollout.sample_starts(tiny_world, tiny_cfg, jax.random.key(7), 4)
    flipped = jnp.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x
    return s._replace(qpos=s.qpos.at[3, 3:7].set(flipped).at[3, 2].set(0.3))


@pytest.fixture(scope="module")
def both(tiny_world, tiny_cfg, tiny_analyser, starts):
    genome = ann.prior_mean(tiny_cfg.ann)
    ev_native = native.evaluate(tiny_world, tiny_cfg, genome, starts, record=True, nthread=2)
    return ev_native, tiny_analyser.evaluate(genome, starts)


def test_native_evaluate_has_the_analysers_fields_and_shapes(both):
    n, m = both
    assert n.summary._fields == m.summary._fields
    for f in n.summary._fields:
        a, b = getattr(n.summary, f), getattr(m.summary, f)
        assert a.shape == b.shape and a.dtype == b.dtype, f
    for f in n.trajectory._fields:
        a, b = getattr(n.trajectory, f), getattr(m.trajectory, f)
        assert a.shape == b.shape, f
        assert a.dtype.kind == b.dtype.kind, f


def _swings(contact: np.ndarray) -> np.ndarray:
    """(..., T, 4) foot contacts -> (..., 4) lift-offs: steps where a foot that touched leaves."""
    return (contact[..., :-1, :] & ~contact[..., 1:, :]).sum(axis=-2)


def test_native_and_mjx_episodes_agree(both, tiny_world):
    """Training solver (1 iteration): the same controller and rules, but the unconverged
    contact solvers of float32 MJX and float64 native part ways within a second (the
    torso up to ~7 cm apart at 1 s, as far as it walks), so only the start of the
    episode and the coarse outcome are compared here; the tight closed-loop comparison
    is on the converged solver (``course`` below)."""
    n, m = both
    # the same sensors at step 0 give the same ANN, CPG and targets
    np.testing.assert_allclose(n.trajectory.ctrl[:, 0], m.trajectory.ctrl[:, 0], atol=1e-6)
    # torso paths, at every step: within 0.5 mm over the first 10 steps (seen: 76 um),
    # 5 mm over the first 20 (seen: 1.3 mm); then they part (2 cm at step 50)
    drift = np.linalg.norm(n.trajectory.pos[:3] - m.trajectory.pos[:3], axis=-1)
    assert drift[:, :10].max() < 5e-4, drift[:, :10].max()
    assert drift[:, :20].max() < 5e-3, drift[:, :20].max()
    np.testing.assert_allclose(n.summary.fitness[:3], m.summary.fitness[:3], rtol=0.02)  # seen: 0.5 %
    for f in ("reached", "fallen", "unstable", "crossed"):
        np.testing.assert_array_equal(getattr(n.summary, f), getattr(m.summary, f), err_msg=f)
    # every foot swings (lifts off the floor and comes back) in both engines, and the
    # contact bookkeeping sees it at the same steps, mostly
    for ev in (n, m):
        cf = ev.trajectory.contact_floor[:3]
        assert (_swings(cf) >= 1).all() and ((~cf).sum(axis=1) >= 10).all() and (cf.sum(axis=1) >= 10).all()
    cf_n, cf_m = n.trajectory.contact_floor[:3], m.trajectory.contact_floor[:3]
    assert (cf_n[:, :20] == cf_m[:, :20]).mean() > 0.95
    assert (cf_n == cf_m).mean() > 0.8


COURSE = {
    # a short course the prior genome walks to the goal of in under 5 s (4.3-4.6 s): the
    # step 0.31 m ahead and 1 cm high (the paper's 5 cm stops the prior at its face), the
    # goal 0.54 m beyond it (the torso arrives ~0.6 m on, by when the hind feet, 0.18 m
    # behind it, are past the face: crossed before reached)
    "world.step_x": 0.31,
    "world.step_height_ratio": 0.05,
    "world.goal_x": 0.85,
    # a converged contact solver: then float32 MJX and float64 native stay together
    "world.iterations": 4,
    "world.ls_iterations": 8,
    "rollout.episode_seconds": 5.0,
}


@pytest.fixture(scope="module")
def course():
    """The prior genome on COURSE from two starts it reaches the goal from, in both engines:
    (native Evaluation, MJX Evaluation, config)."""
    from quadstep.core import analysis, config

    cfg = config.replace(config.default_config(), COURSE)
    w = world_mod.load(cfg.world)
    s = rollout.sample_starts(w, cfg, jax.random.key(7), 4)
    s = jax.tree.map(lambda x: x[jnp.array([1, 3])], s)
    genome = ann.prior_mean(cfg.ann)
    mjx_ev = analysis.Analyser(w, cfg, n=2).evaluate(genome, s)
    return native.evaluate(w, cfg, genome, s, record=True, nthread=2), mjx_ev, cfg


def test_both_engines_walk_the_course_and_report_the_same_success(course):
    n, m, cfg = course
    for ev in (n, m):
        s = ev.summary
        assert s.reached.all() and s.crossed.all(), (s.reached, s.crossed, s.final_distance)
        assert not s.fallen.any() and not s.unstable.any()
        assert ev.success.all()
        assert (s.foot_on_step >= 0).all() and (s.steps_to_cross < s.steps_to_goal).all()
    # the same outcomes, at the same steps (within a step or two: the float32 / float64
    # engines part by a few mm while the hind legs climb)
    np.testing.assert_allclose(n.summary.steps_to_goal, m.summary.steps_to_goal, atol=2)
    np.testing.assert_allclose(n.summary.foot_on_step, m.summary.foot_on_step, atol=3)
    np.testing.assert_allclose(n.summary.fitness, m.summary.fitness, rtol=0.02)
    np.testing.assert_allclose(n.summary.final_distance, m.summary.final_distance, atol=3e-3)
    # both end the episode at the arrival: the cap for every remaining step
    for ev in (n, m):
        for k, t in enumerate(ev.summary.steps_to_goal):
            assert ev.trajectory.active[k, : t + 1].all() and not ev.trajectory.active[k, t + 1 :].any()
            np.testing.assert_array_equal(ev.trajectory.reward[k, t:], cfg.fitness.cap)


def test_both_engines_swing_every_foot_and_stay_together_over_the_course(course):
    n, m, _ = course
    for ev in (n, m):
        touch = ev.trajectory.contact_floor | ev.trajectory.contact_step
        # a walk: every foot lifts off again and again (25-77 times here), in the air
        # for a third to two thirds of the episode
        assert (_swings(touch) >= 10).all(), _swings(touch)
        assert ((~touch).sum(axis=1) >= 100).all() and (touch.sum(axis=1) >= 100).all()
    # the torso, at every step: within 0.1 mm over the walk to the step (3 s; seen: < 12 um),
    # within 1 cm over the whole episode up to the arrival (it walks 0.7 m).  Seen: 30 um;
    # but the hind legs' climb amplifies float32 rounding, and with this batch padded to
    # 4 starts (another XLA vector width) one start parted by 2.8 mm before arriving
    # (and by 1.1 cm after it, where the episode is over and the physics no longer counts)
    drift = np.linalg.norm(n.trajectory.pos - m.trajectory.pos, axis=-1)
    assert drift[:, :300].max() < 1e-4, drift[:, :300].max()
    running = n.trajectory.active | m.trajectory.active
    assert np.where(running, drift, 0.0).max() < 1e-2, np.where(running, drift, 0.0).max()
    walked = np.linalg.norm(m.trajectory.pos[:, -1, :2] - m.trajectory.pos[:, 0, :2], axis=-1)
    assert (walked > 0.5).all(), walked
    for f in ("contact_floor", "contact_step"):
        agree = (getattr(n.trajectory, f) == getattr(m.trajectory, f)).mean()
        assert agree > 0.97, (f, agree)


def test_an_upside_down_start_has_fallen_in_both_engines(both):
    for ev in both:
        assert ev.summary.fallen[3] and not ev.summary.reached[3]
        assert ev.summary.fitness[3] == 0.0
        assert not ev.trajectory.active[3].any()
        assert ev.summary.fitness[:3].min() > 0


def test_population_layout_and_thread_count_do_not_change_results(tiny_world, tiny_cfg, starts):
    g = ann.sample(tiny_cfg.ann, jax.random.key(1), 2)
    pop = jnp.stack([g[0], g[1], g[0]])
    ev = native.evaluate(tiny_world, tiny_cfg, pop, starts, nthread=2)
    assert ev.trajectory is None
    assert ev.summary.fitness.shape == (3, 4) and ev.summary.foot_on_step.shape == (3, 4, 4)
    np.testing.assert_array_equal(ev.summary.fitness[0], ev.summary.fitness[2])
    assert not np.array_equal(ev.summary.fitness[0], ev.summary.fitness[1])
    one = native.evaluate(tiny_world, tiny_cfg, pop, starts, nthread=1)
    for a, b in zip(ev.summary, one.summary, strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_genome_shape_says_what_to_pass(tiny_world, tiny_cfg, starts):
    with pytest.raises(ValueError, match=r"pass one genome \(400,\) or a population"):
        native.evaluate(tiny_world, tiny_cfg, np.zeros(399), starts)
    with pytest.raises(ValueError, match="at least one simulation"):
        native.Native(tiny_world, tiny_cfg, 0)
