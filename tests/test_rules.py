"""The episode rules (``rules.Rules``) on constructed sensor sequences, as each engine runs them.

Both engines score an episode with ``rules.Rules`` alone: MJX's scan calls them in JAX,
the native engine runs the numba kernel generated from them, and the product judges
success with ``Rules.summary`` and ``success.episode_success``.  Here the rules are fed
torso and foot paths built by hand (no physics), so every outcome (reached, crossed, the
climbing order, falls and blow-ups before and after the goal) is known in advance and
checked exactly, in each of the orders the engines call them in and in the compiled
native kernel itself.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep import config
from quadstep import constants as C
from quadstep.engines import native_kernels
from quadstep.model import controller, cpg, rules, success

T = 200
OFFSETS = np.array([0.15, 0.17, -0.15, -0.13])
"""Foot x - torso x (m) of FL, FR, HL, HR: FR leads, then FL, HR, HL (the paper's order)."""
STANCE = np.array([0, 1, 2, 3])
"""Each foot stands 3 steps in 4, in a pattern shifted by this (its first touch of the
step's top is its first stance beyond the face, not its crossing)."""


class Seq(NamedTuple):
    """What the physics would report at each of T control steps."""

    pos: np.ndarray  # (T, 3) torso (m)
    heading: np.ndarray  # (T, 3) torso x axis
    up_z: np.ndarray  # (T,)
    foot: np.ndarray  # (T, 4, 3) foot sites (m)
    top: np.ndarray  # (T, 4) foot touches the step's top
    blew_up: np.ndarray  # (T,) the physics step from this state was discarded


def walk(world, x_end: float = 1.1, y: float = 0.0, t: int = T) -> Seq:
    """A torso walking straight and upright from the start to (x_end, y), feet on the
    floor, then on the step's top once beyond its face (in stance 3 steps of 4)."""
    x = np.linspace(world.start_pos[0], x_end, t)
    pos = np.stack([x, np.full(t, y), np.full(t, world.start_pos[2])], axis=1)
    foot_x = x[:, None] + OFFSETS
    beyond = foot_x > world.cfg.step_x + foot_r(world)
    foot_z = np.where(beyond, world.step_height, 0.0) + foot_r(world)
    foot_y = np.broadcast_to(y + np.array([0.1, -0.1, 0.1, -0.1]), foot_x.shape)
    stance = (np.arange(t)[:, None] + STANCE) % 4 != 0
    return Seq(
        pos=pos,
        heading=np.tile([1.0, 0.0, 0.0], (t, 1)),
        up_z=np.ones(t),
        foot=np.stack([foot_x, foot_y, foot_z], axis=-1),
        top=beyond & stance,
        blew_up=np.zeros(t, bool),
    )


def foot_r(world) -> float:
    return float(world.model.geom_size[world.foot_geoms[0], 0])


def blow_up(seq: Seq, t: int) -> Seq:
    """The physics step from state t is non-finite: both engines discard it, so the rules
    read state t again at every later step, and every later step blows up again."""
    frozen = {f: getattr(seq, f).copy() for f in ("pos", "heading", "up_z", "foot", "top")}
    for a in frozen.values():
        a[t + 1 :] = a[t]
    blew = seq.blew_up.copy()
    blew[t:] = True
    return seq._replace(**frozen, blew_up=blew)


def tip(seq: Seq, t: int, up_z: float, until: int | None = None) -> Seq:
    """The torso's up axis has z = up_z from step t (to step ``until``, or the end)."""
    u = seq.up_z.copy()
    u[t:until] = up_z
    return seq._replace(up_z=u)


def _play(rules, order, s):
    """Feed a Seq through the rules in one engine's call order; (Summary, r (T,), active (T,))."""
    n = s.pos.shape[0]
    obs = controller.Observation(
        goal_local=jnp.zeros((n, 3)),
        step_dx=s.pos[:, 0] - rules.step_x,
        j1=jnp.zeros((n, 4)),
        up_z=s.up_z,
        pos=s.pos,
        heading=s.heading,
    )
    steps = jnp.arange(n, dtype=jnp.int32)

    if order == "mjx":  # engines.mjx.make_rollout: update -> physics -> mark_unstable

        def body(ep, x):
            o, foot, top, blew, i = x
            ep, r, active = rules.update(ep, o, foot, top, i, n)
            return rules.mark_unstable(ep, blew), (r, active)

        ep, (r, active) = jax.lax.scan(body, rules.init(jnp.float32), (obs, s.foot, s.top, s.blew_up, steps))
    else:  # the native kernel's: mark the previous step's blow-up -> update -> physics; mark at the end

        def body(c, x):
            ep, prev = c
            o, foot, top, blew, i = x
            ep, r, active = rules.update(rules.mark_unstable(ep, prev), o, foot, top, i, n)
            return (ep, blew), (r, active)

        c0 = (rules.init(jnp.float32), jnp.array(False))
        (ep, last), (r, active) = jax.lax.scan(body, c0, (obs, s.foot, s.top, s.blew_up, steps))
        ep = rules.mark_unstable(ep, last)
    return rules.summary(ep), r, active


def sensordata(world, pos: np.ndarray, heading: np.ndarray, up_z: float) -> np.ndarray:
    """The sensordata a torso at ``pos`` with this heading and up z reports (what the rules
    read; the goal in the torso frame and the joint angles zero, as ``_play`` feeds them)."""
    sd = np.zeros(world.model.nsensordata)
    sd[world.sensor[C.SENSOR_POS]] = pos
    sd[world.sensor[C.SENSOR_HEADING]] = heading
    sd[world.sensor[C.SENSOR_UP].start + 2] = up_z
    sd[world.sensor[C.SENSOR_STEP].start] = pos[0] - world.cfg.step_x
    return sd


def _play_kernel(world, kernels, s: Seq):
    """The compiled native kernel (``native_kernels``: the numba code generated from the rules
    and the controller), called as MuJoCo's callback calls it, on the Seq: the state of step
    i reported at callback i (the kernel's one-step delay bypassed: the row's ``prev`` is
    set to what it reports), a blow-up of step i as an insane state at callback i + 1, and
    the host's check of the last step at the end.  (Summary, r (T,), active (T,)), float64."""
    spec, k, c = kernels.spec, kernels.module, kernels.consts
    n, lay = s.pos.shape[0], spec.row
    cpgs = cpg.CPGState(np.zeros((1, cpg.N_CPG, 2)), np.zeros((1, cpg.N_CPG, 2)))
    row = native_kernels.initial_rows(spec, cpgs, np.zeros((1, spec.model.cfg.ann.n_genes)), n)[0]
    rs, actives = [], []
    for i in range(n):
        r = lay.unpack_rows(row)
        site = np.zeros((spec.n_sites, 3))
        site[list(spec.model.foot_sites)] = s.foot[i]
        feet = rules.Feet(np.zeros(4, bool), np.asarray(s.top[i]), np.asarray(s.top[i]))
        sd = sensordata(world, s.pos[i], s.heading[i], s.up_z[i])
        now = r.prev._replace(sensordata=sd, foot_xyz=s.foot[i], feet=feet)
        row = lay.pack(r._replace(prev=now, feet=feet), np)
        qpos, qvel = np.zeros(spec.nq), np.zeros(spec.nv)
        qpos[:3] = s.pos[i]
        if i > 0 and s.blew_up[i - 1]:
            qvel[0] = 1e3  # past rules.MAX_SPEED
        rec = np.zeros(spec.record.size)
        k.step(c["step"], row, sd, site.reshape(-1), qpos, qvel, np.zeros(spec.nu), rec)
        traj = spec.record.unpack_rows(rec)
        rs.append(float(traj.reward))
        actives.append(bool(traj.active))
    rows = row[None].copy()
    qpos, qvel = np.zeros((1, spec.nq)), np.zeros((1, spec.nv))
    qpos[0, :3] = s.pos[-1]
    qvel[0, 0] = 1e3 if s.blew_up[-1] else 0.0
    k.last_rows(c["last"], rows, qpos, qvel)
    summary = jax.tree.map(lambda a: a[0], native_kernels.summaries(kernels, rows))
    return summary, np.array(rs), np.array(actives)


@pytest.fixture(scope="module")
def play(tiny_world, tiny_cfg):
    """play(seq, at_goal="end", order="mjx") -> numpy (Summary, r (T,), active (T,));
    one compiled scan per (at_goal, order), shared by the module."""
    compiled = {}

    def run(seq: Seq, at_goal: str = "end", order: str = "mjx"):
        cfg = config.replace(tiny_cfg, {"fitness.at_goal": at_goal})
        if order == "kernel":
            return _play_kernel(tiny_world, native_kernels.build(tiny_world, cfg), seq)
        if (at_goal, order) not in compiled:
            compiled[at_goal, order] = jax.jit(functools.partial(_play, rules.Rules(tiny_world, cfg), order))
        arrays = Seq(*(jnp.asarray(a, jnp.float32 if a.dtype.kind == "f" else bool) for a in seq))
        return jax.tree.map(np.asarray, compiled[at_goal, order](arrays))

    return run


def reference(world, fcfg, seq: Seq):
    """Eq (9) per step in float64, and the first step within the goal radius (-1: none)."""
    to_goal = world.goal[:2] - seq.pos[:, :2]
    dist = np.linalg.norm(to_goal, axis=1)
    h = seq.heading[:, :2]
    cos_a = (h * to_goal).sum(1) / (np.linalg.norm(h, axis=1) * dist)
    r = 1.0 / np.maximum(dist / fcfg.distance_unit - cos_a, fcfg.min_denominator)
    inside = np.nonzero(dist < world.cfg.goal_radius)[0]
    return r, dist, int(inside[0]) if len(inside) else -1


def first_on_top(seq: Seq) -> np.ndarray:
    """(4,) first step each foot touched the step's top (-1: never)."""
    return np.where(seq.top.any(0), seq.top.argmax(0), -1)


ORDERS = ["mjx", "native", "kernel"]
"""How the rules are played: in JAX in the MJX scan's order and in the native kernel's, and
by the compiled native kernel itself."""


# --- the success path: what the product reports for a walk over the step to the goal ---


@pytest.mark.parametrize("order", ORDERS)
def test_walking_over_the_step_to_the_goal_reaches_crosses_and_succeeds(play, tiny_world, tiny_cfg, order):
    seq = walk(tiny_world)
    s, r, active = play(seq, order=order)
    ref_r, dist, t_goal = reference(tiny_world, tiny_cfg.fitness, seq)
    cap = tiny_cfg.fitness.cap
    assert 0 < t_goal < T - 20
    assert s.reached and s.crossed and not s.fallen and not s.unstable
    assert success.episode_success(s)
    assert s.steps_to_goal == t_goal
    # eq (9) until the goal; the arrival earns the cap for it and every step to the end
    np.testing.assert_allclose(r[:t_goal], ref_r[:t_goal], rtol=1e-5)
    assert r[t_goal] == cap * (T - t_goal) and (r[t_goal + 1 :] == 0).all()
    np.testing.assert_allclose(s.fitness, ref_r[:t_goal].sum() + cap * (T - t_goal), rtol=1e-5)
    # the episode ended at the goal: the distances are the arrival's
    assert active[: t_goal + 1].all() and not active[t_goal + 1 :].any()
    np.testing.assert_allclose(s.final_distance, dist[t_goal], rtol=1e-5)
    np.testing.assert_allclose(s.min_distance, dist[t_goal], rtol=1e-5)
    # the legs climbed in the order their feet first stood on the step's top
    on_top = first_on_top(seq)
    assert (on_top >= 0).all() and on_top.max() < t_goal
    np.testing.assert_array_equal(s.foot_on_step, on_top)
    assert s.steps_to_cross == on_top.max()
    assert success.order_from_first_steps(s.foot_on_step) == ("FR", "FL", "HR", "HL")


def test_stopping_short_of_the_goal_is_no_success(play, tiny_world):
    seq = walk(tiny_world, x_end=0.9)  # 0.3 m from the goal, radius 0.25
    s, r, active = play(seq)
    assert s.crossed and not s.reached and not s.fallen and s.steps_to_goal == -1
    assert active.all() and not success.episode_success(s)
    np.testing.assert_allclose(s.final_distance, 0.3, atol=1e-5)


@pytest.mark.parametrize("y,reached", [(0.24, True), (0.26, False)])
def test_the_goal_radius_is_the_worlds(play, tiny_world, y, reached):
    """The goal is reached within world.goal_radius (0.25 m) of it, sideways too."""
    assert tiny_world.cfg.goal_radius == 0.25
    s, _, _ = play(walk(tiny_world, x_end=1.2, y=y))
    assert bool(s.reached) == reached and bool(success.episode_success(s)) == reached
    assert (s.min_distance < 0.25) == reached and s.min_distance > y - 1e-5


def test_every_foot_must_be_past_the_face_before_the_goal(play, tiny_world):
    seq = walk(tiny_world)
    face = tiny_world.cfg.step_x + foot_r(tiny_world)
    seq.foot[:, 3, 0] = np.minimum(seq.foot[:, 3, 0], face)  # HR never leaves the face
    seq.top[:, 3] = False
    s, _, _ = play(seq)
    assert s.reached and not s.crossed and not success.episode_success(s)
    assert s.foot_on_step[3] == -1 and s.steps_to_cross == -1
    assert success.order_from_first_steps(s.foot_on_step) == ("FR", "FL", "HL")
    # a foot that crosses (and stands on the top) only after the arrival does not count
    t_goal = int(s.steps_to_goal)
    seq.foot[t_goal + 5 :, 3, 0] = face + 0.1
    seq.top[t_goal + 5 :, 3] = True
    s2, _, _ = play(seq)
    assert s2.reached and not s2.crossed and s2.foot_on_step[3] == -1
    assert not success.episode_success(s2)


# --- reaching the goal ends the episode: nothing after it spoils it ---


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("up_z", [0.2, -1.0], ids=["tilted-78deg", "upside-down"])
def test_falling_after_the_goal_keeps_the_cap_and_the_success(play, tiny_world, tiny_cfg, order, up_z):
    upright = walk(tiny_world)
    s0, r0, _ = play(upright, order=order)
    t_goal = int(s0.steps_to_goal)
    s, r, active = play(tip(upright, t_goal + 10, up_z), order=order)
    assert s.reached and not s.fallen and success.episode_success(s)
    assert s.fitness == s0.fitness, (float(s.fitness), float(s0.fitness))
    assert r[t_goal] == tiny_cfg.fitness.cap * (T - t_goal)  # every remaining step's cap, at once
    np.testing.assert_array_equal(r, r0)
    for f in s._fields:  # the same outcome as staying upright, to the bit
        np.testing.assert_array_equal(getattr(s, f), getattr(s0, f), err_msg=f)


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("after", [0, 5], ids=["from-the-arrival-state", "5-steps-later"])
def test_blowing_up_after_the_goal_keeps_the_cap_and_the_success(play, tiny_world, tiny_cfg, order, after):
    upright = walk(tiny_world)
    s0, r0, _ = play(upright, order=order)
    t_goal = int(s0.steps_to_goal)
    s, r, _ = play(blow_up(upright, t_goal + after), order=order)
    outcome = dict(
        unstable=bool(s.unstable), fitness=float(s.fitness), success=bool(success.episode_success(s))
    )
    assert outcome == dict(unstable=False, fitness=float(s0.fitness), success=True)
    assert r[t_goal] == tiny_cfg.fitness.cap * (T - t_goal) and (r[t_goal + 1 :] == 0).all()
    for f in s._fields:
        np.testing.assert_array_equal(getattr(s, f), getattr(s0, f), err_msg=f)


# --- before the goal, a fall or a blow-up still ends the episode ---


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("before", [10, 0], ids=["10-steps-before", "on-arriving"])
def test_a_fall_before_the_goal_ends_the_episode(play, tiny_world, tiny_cfg, order, before):
    seq = walk(tiny_world)
    ref_r, dist, t_goal = reference(tiny_world, tiny_cfg.fitness, seq)
    t_fall = t_goal - before
    # tilted past 60 deg for one step only: getting up again does not resume the episode
    s, r, active = play(tip(seq, t_fall, 0.2, until=t_fall + 1), order=order)
    assert s.fallen and not s.reached and not s.unstable and s.steps_to_goal == -1
    assert not success.episode_success(s)
    assert active[:t_fall].all() and not active[t_fall:].any()
    np.testing.assert_array_equal(r[t_fall:], 0.0)
    np.testing.assert_allclose(s.fitness, ref_r[:t_fall].sum(), rtol=1e-5)
    np.testing.assert_allclose(s.final_distance, dist[t_fall - 1], rtol=1e-5)


@pytest.mark.parametrize("order", ORDERS)
def test_a_blow_up_before_the_goal_scores_zero(play, tiny_world, tiny_cfg, order):
    seq = walk(tiny_world)
    _, _, t_goal = reference(tiny_world, tiny_cfg.fitness, seq)
    s, r, active = play(blow_up(seq, t_goal - 1), order=order)  # the step into the goal blows up
    assert s.unstable and not s.reached and not s.fallen and s.fitness == 0.0
    assert not success.episode_success(s)
    assert active[:t_goal].all() and not active[t_goal:].any()


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("after", [5, 0], ids=["5-steps-after", "the-falling-step"])
def test_a_blow_up_after_a_fall_keeps_the_fall(play, tiny_world, tiny_cfg, order, after):
    """A fall ends the episode: what its physics does next (here: blows up) is not recorded,
    so the native engine may stop stepping it (``EpisodeRules.running``)."""
    seq = walk(tiny_world)
    ref_r, _, t_goal = reference(tiny_world, tiny_cfg.fitness, seq)
    t_fall = t_goal - 20
    s, r, active = play(blow_up(tip(seq, t_fall, 0.2), t_fall + after), order=order)
    assert s.fallen and not s.unstable and not s.reached
    assert active[:t_fall].all() and not active[t_fall:].any()
    np.testing.assert_allclose(s.fitness, ref_r[:t_fall].sum(), rtol=1e-5)


# --- at_goal="continue": eq (9) runs on after the goal, and so do falls and blow-ups ---


def test_continue_keeps_scoring_eq9_after_the_goal(play, tiny_world, tiny_cfg):
    seq = walk(tiny_world, x_end=1.6)  # walks on 0.4 m past the goal
    ref_r, dist, t_goal = reference(tiny_world, tiny_cfg.fitness, seq)
    s, r, active = play(seq, at_goal="continue")
    assert s.reached and s.steps_to_goal == t_goal and s.crossed and success.episode_success(s)
    assert active.all()
    np.testing.assert_allclose(r, ref_r, rtol=1e-5)
    assert r[-1] < tiny_cfg.fitness.cap / 2  # walking away from the goal earns less
    np.testing.assert_allclose(s.fitness, ref_r.sum(), rtol=1e-5)
    np.testing.assert_allclose(s.final_distance, dist[-1], rtol=1e-5)
    np.testing.assert_allclose(s.min_distance, dist.min(), atol=1e-6)


def test_continue_lets_a_fall_or_a_blow_up_after_the_goal_spoil_it(play, tiny_world, tiny_cfg):
    seq = walk(tiny_world)
    ref_r, _, t_goal = reference(tiny_world, tiny_cfg.fitness, seq)
    s, r, _ = play(tip(seq, t_goal + 10, 0.2), at_goal="continue")
    assert s.reached and s.fallen and not success.episode_success(s)
    np.testing.assert_array_equal(r[t_goal + 10 :], 0.0)
    np.testing.assert_allclose(s.fitness, ref_r[: t_goal + 10].sum(), rtol=1e-5)
    s, _, _ = play(blow_up(seq, t_goal + 5), at_goal="continue")
    assert s.reached and s.unstable and s.fitness == 0.0 and not success.episode_success(s)


@pytest.mark.parametrize(
    "make",
    [
        lambda w: walk(w, x_end=0.9),
        lambda w: tip(walk(w, x_end=0.9), 120, 0.2),
        lambda w: blow_up(walk(w, x_end=0.9), 150),
    ],
    ids=["short", "fall", "blow-up"],
)
def test_the_goal_rule_changes_nothing_in_an_episode_that_never_reaches_it(play, tiny_world, make):
    seq = make(tiny_world)
    end, r_end, a_end = play(seq, at_goal="end")
    cont, r_cont, a_cont = play(seq, at_goal="continue")
    assert not end.reached
    for f in end._fields:
        np.testing.assert_array_equal(getattr(end, f), getattr(cont, f), err_msg=f)
    np.testing.assert_array_equal(r_end, r_cont)
    np.testing.assert_array_equal(a_end, a_cont)
