"""Episodes: randomised starts, and population x starts rolled out as one scan.

``make_evaluate`` builds the training path: every genome of a population from
every one of K shared starts, vmapped over population x starts and scanned over
the episode's steps, keeping only a per-episode ``Summary`` (memory grows with
the population, not with the episode).  ``make_rollout(record=True)`` builds the
analysis path, which also returns the per-step ``Trajectory``.

All genomes of a generation are scored from the same K starts (common random
numbers): differences in fitness are differences between genomes, not luck of
the draw.  Each start perturbs the CPGs' initial states and, a little, the pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from quadstep import ann, controller, cpg, fitness
from quadstep import constants as C
from quadstep._mjx import mjx
from quadstep.world import World

if TYPE_CHECKING:
    from quadstep.config import Config


@dataclass(frozen=True)
class RolloutConfig:
    """Attributes:
    episode_seconds: episode length (s); steps = episode_seconds / world.timestep.
    n_starts: randomised starts each genome is scored from, per generation.
    cpg_init_scale: CPG x states start uniform in [0, scale).
    yaw_noise_deg: start heading uniform in +-this (deg).
    pos_noise: start x, y uniform in +-this (m).
    joint_noise_deg: start joint angles uniform in +-this (deg).
    aggregate: how a genome's K start fitnesses become one: "mean", "min", or
      "qNN" (the NN-th percentile, e.g. "q25").
    """

    episode_seconds: float = 15.0
    n_starts: int = 4
    cpg_init_scale: float = 0.5
    yaw_noise_deg: float = 5.0
    pos_noise: float = 0.02
    joint_noise_deg: float = 2.0
    aggregate: str = "mean"

    def check(self) -> None:
        if not self.episode_seconds > 0:
            raise ValueError(f"rollout.episode_seconds={self.episode_seconds} must be > 0")
        if self.n_starts < 1:
            raise ValueError(f"rollout.n_starts={self.n_starts} must be >= 1")
        if self.aggregate not in ("mean", "min") and not (
            self.aggregate.startswith("q") and self.aggregate[1:].isdigit()
        ):
            raise ValueError(
                f"rollout.aggregate={self.aggregate!r}: choose 'mean', 'min' or 'qNN' (e.g. 'q25')"
            )


def n_steps(cfg: Config) -> int:
    return max(1, round(cfg.rollout.episode_seconds / cfg.world.timestep))


class Start(NamedTuple):
    """One randomised start: qpos (nq,) and the CPG state (8, 2) x2."""

    qpos: jax.Array
    cpg: cpg.CPGState


def sample_starts(world: World, cfg: Config, key: jax.Array, n: int) -> Start:
    """n starts, each array with a leading axis n."""
    r = cfg.rollout
    k_cpg, k_yaw, k_pos, k_joint = jax.random.split(key, 4)
    qpos0 = jnp.asarray(world.model.qpos0)
    yaw = jnp.deg2rad(r.yaw_noise_deg) * jax.random.uniform(k_yaw, (n,), minval=-1, maxval=1)
    xy = r.pos_noise * jax.random.uniform(k_pos, (n, 2), minval=-1, maxval=1)
    nj = world.model.nq - 7
    dq = jnp.deg2rad(r.joint_noise_deg) * jax.random.uniform(k_joint, (n, nj), minval=-1, maxval=1)
    quat = jnp.stack([jnp.cos(yaw / 2), jnp.zeros(n), jnp.zeros(n), jnp.sin(yaw / 2)], axis=1)
    qpos = jnp.tile(qpos0, (n, 1))
    qpos = qpos.at[:, 0:2].add(xy).at[:, 3:7].set(quat).at[:, 7:].add(dq)
    cpgs = jax.vmap(lambda k: cpg.init(k, r.cpg_init_scale))(jax.random.split(k_cpg, n))
    return Start(qpos, cpgs)


class Summary(NamedTuple):
    """Per-episode results (scalars per rollout; (4,) for the per-leg fields).

    fitness: E of eq (9).  final_distance: torso-goal distance when the episode
    ended (goal reached, fall, or time out) (m).  min_distance (m).  reached:
    the torso came within the goal radius.  fallen: tilted past the limit
    before reaching the goal.  unstable: the physics went non-finite or past
    sane bounds (``_sane``); the episode stopped there and scores 0, the worst E.
    crossed: every foot has been beyond the step's face.  steps_to_goal,
    steps_to_cross: step index (-1: never).  foot_on_step: step index when each
    foot first touched the top of the step (-1: never), (4,).
    """

    fitness: jax.Array
    final_distance: jax.Array
    min_distance: jax.Array
    reached: jax.Array
    fallen: jax.Array
    unstable: jax.Array
    crossed: jax.Array
    steps_to_goal: jax.Array
    steps_to_cross: jax.Array
    foot_on_step: jax.Array


class Trajectory(NamedTuple):
    """Per-step records, each with a leading time axis T.

    pos (T, 3) torso position (m); heading (T, 3) torso x axis; up_z (T,);
    qpos_joints (T, 12) joint angles (rad, actuator order); ctrl (T, 12)
    targets (rad); cpg_y (T, 8, 2) CPG outputs; feed, b (T, 8); reward (T,);
    active (T,) the episode is still running; foot_pos (T, 4, 3);
    contact_floor, contact_step (T, 4) feet touching the floor / the step;
    qpos (T, nq) the full MuJoCo state's positions (free joint then joints: what
    ``quadstep.video`` renders).
    """

    pos: jax.Array
    heading: jax.Array
    up_z: jax.Array
    qpos_joints: jax.Array
    ctrl: jax.Array
    cpg_y: jax.Array
    feed: jax.Array
    b: jax.Array
    reward: jax.Array
    active: jax.Array
    foot_pos: jax.Array
    contact_floor: jax.Array
    contact_step: jax.Array
    qpos: jax.Array


class _Carry(NamedTuple):
    data: mjx.Data
    cpg: cpg.CPGState
    fitness: jax.Array
    alive: jax.Array
    reached: jax.Array
    unstable: jax.Array
    last_distance: jax.Array
    min_distance: jax.Array
    crossed: jax.Array  # (4,) bool
    steps_to_goal: jax.Array
    foot_on_step: jax.Array  # (4,) int


MAX_SPEED = 100.0
"""Largest sane |qvel| (m/s or rad/s); beyond it the integration has blown up."""
MAX_EXTENT = 50.0
"""Largest sane distance of the torso from the origin (m)."""


def _sane(d) -> jax.Array:
    """The state is finite and within bounds a walking creature can reach."""
    finite = jnp.isfinite(d.qpos).all() & jnp.isfinite(d.qvel).all()
    bounded = (jnp.abs(d.qvel).max() < MAX_SPEED) & (jnp.abs(d.qpos[:3]).max() < MAX_EXTENT)
    return finite & bounded


def _contact_maps(world: World, mx) -> tuple[np.ndarray, np.ndarray]:
    """(ncon, 4) 0/1 matrices: contact c is foot f with the floor / with the step."""
    geom = np.asarray(mjx.make_data(mx)._impl.contact.geom)
    feet = world.foot_geoms
    floor = world.ids(mujoco.mjtObj.mjOBJ_GEOM, [C.FLOOR_GEOM])[0]
    step = world.ids(mujoco.mjtObj.mjOBJ_GEOM, [C.STEP_GEOM])[0]
    on_floor = np.zeros((len(geom), 4), np.float32)
    on_step = np.zeros((len(geom), 4), np.float32)
    for c, (g1, g2) in enumerate(geom):
        for f, fg in enumerate(feet):
            if fg in (g1, g2):
                other = g2 if g1 == fg else g1
                on_floor[c, f] = other == floor
                on_step[c, f] = other == step
    return on_floor, on_step


def make_rollout(world: World, cfg: Config, record: bool = False):
    """Build ``rollout(mx, genome, start) -> Summary`` (or ``(Summary, Trajectory)``).

    mx is the mjx.Model (``mjx.put_model(world.model)``), passed as an argument so
    that it is not baked into the compiled code.  The function is pure and not
    jitted: vmap and jit it where it is used.
    """
    fcfg = cfg.fitness
    steps = n_steps(cfg)
    mx0 = mjx.put_model(world.model)
    template = mjx.make_data(mx0)
    on_floor, on_step = _contact_maps(world, mx0)
    foot_sites = world.ids(mujoco.mjtObj.mjOBJ_SITE, C.FOOT_SITES)
    goal_xy = jnp.asarray(world.goal[:2])
    step_x = world.cfg.step_x
    foot_r = float(world.model.geom_size[world.foot_geoms[0], 0])
    step_top = world.step_height
    end_at_goal = fcfg.at_goal == "end"
    radius = world.cfg.goal_radius

    def rollout(mx, genome: jax.Array, start: Start):
        params = ann.unflatten(cfg.ann, genome)
        dtype = template.qpos.dtype
        data = template.replace(qpos=start.qpos.astype(dtype))
        data = mjx.forward(mx, data)
        zero = jnp.zeros((), dtype)
        carry0 = _Carry(
            data=data,
            cpg=start.cpg,
            fitness=zero,
            alive=jnp.array(True),
            reached=jnp.array(False),
            unstable=jnp.array(False),
            last_distance=jnp.asarray(world.start_distance, dtype),
            min_distance=jnp.asarray(world.start_distance, dtype),
            crossed=jnp.zeros(4, bool),
            steps_to_goal=jnp.array(-1, jnp.int32),
            foot_on_step=jnp.full(4, -1, jnp.int32),
        )

        def body(c: _Carry, i):
            d = c.data
            obs = controller.observe(world, d.sensordata)
            to_goal = goal_xy - obs.pos[:2]
            dist = jnp.linalg.norm(to_goal)
            cos_a = fitness.heading_cos(obs.heading[:2], to_goal)

            # Is the episode still running at this state?  (c.unstable: the physics
            # blew up at an earlier step and has been frozen since.)
            upright = obs.up_z >= fcfg.min_up_z
            running = c.alive & ~(c.reached & end_at_goal)
            alive = c.alive & ~c.unstable & upright
            active = running & alive
            reached_now = active & (dist < radius) & ~c.reached
            reached = c.reached | reached_now
            r = jnp.where(active, fitness.step_reward(fcfg, dist, cos_a), 0.0)
            if end_at_goal:
                r = jnp.where(reached & alive, fcfg.cap, r)

            # Feet: beyond the step face; first touch of the step's top.
            contact = d._impl.contact
            touching = (contact.dist <= 0.0).astype(jnp.float32)
            top = (contact.pos[:, 2] > step_top - 0.25 * foot_r).astype(jnp.float32)
            foot_step_top = (touching * top) @ on_step > 0
            foot_xyz = d.site_xpos[foot_sites]
            crossed = c.crossed | (active & (foot_xyz[:, 0] > step_x + foot_r))
            first_top = (c.foot_on_step < 0) & foot_step_top & active
            foot_on_step = jnp.where(first_top, i, c.foot_on_step)

            cpg_state, ctrl, out = controller.step(world, cfg.ann, cfg.cpg, params, c.cpg, obs)
            nd = mjx.step(mx, d.replace(ctrl=ctrl.astype(dtype)))
            # Unstable physics is contained: a step that leaves the state non-finite
            # or past sane bounds is discarded, and the episode stops there.
            blew_up = ~_sane(nd)
            nd = jax.tree.map(lambda new, old: jnp.where(blew_up, old, new), nd, d)
            new = _Carry(
                data=nd,
                cpg=cpg_state,
                fitness=c.fitness + r,
                alive=alive,
                reached=reached,
                unstable=c.unstable | blew_up,
                last_distance=jnp.where(active, dist, c.last_distance),
                min_distance=jnp.where(active, jnp.minimum(c.min_distance, dist), c.min_distance),
                crossed=crossed,
                steps_to_goal=jnp.where(reached_now, i, c.steps_to_goal),
                foot_on_step=foot_on_step,
            )
            if not record:
                return new, None
            feed, b = ann.cpg_params(out)
            rec = Trajectory(
                pos=obs.pos,
                heading=obs.heading,
                up_z=obs.up_z,
                qpos_joints=d.qpos[7:],
                ctrl=ctrl,
                cpg_y=cpg.output(c.cpg),
                feed=feed,
                b=b,
                reward=r,
                active=active,
                foot_pos=foot_xyz,
                contact_floor=(touching @ on_floor) > 0,
                contact_step=(touching @ on_step) > 0,
                qpos=d.qpos,
            )
            return new, rec

        final, traj = jax.lax.scan(body, carry0, jnp.arange(steps, dtype=jnp.int32))
        crossed_all = final.crossed.all()
        summary = Summary(
            fitness=jnp.where(final.unstable, 0.0, final.fitness),
            final_distance=final.last_distance,
            min_distance=final.min_distance,
            reached=final.reached,
            fallen=~final.alive & ~final.unstable & ~(final.reached & end_at_goal),
            unstable=final.unstable,
            crossed=crossed_all,
            steps_to_goal=final.steps_to_goal,
            steps_to_cross=jnp.where(crossed_all, jnp.max(final.foot_on_step), -1),
            foot_on_step=final.foot_on_step,
        )
        return (summary, traj) if record else summary

    return rollout


def aggregate(cfg: Config, per_start: jax.Array) -> jax.Array:
    """Combine (P, K) start fitnesses into (P,) per the config."""
    a = cfg.rollout.aggregate
    if a == "mean":
        return per_start.mean(axis=1)
    if a == "min":
        return per_start.min(axis=1)
    return jnp.percentile(per_start, float(a[1:]), axis=1)


def make_evaluate(world: World, cfg: Config, sharding=None):
    """Build ``evaluate(mx, genomes (P, G), starts (K,...)) -> Summary of (P, K)``.

    The P*K episodes run as one vmapped batch; with ``sharding`` (a
    NamedSharding over the batch axis) they are split across devices.
    """
    rollout = make_rollout(world, cfg, record=False)
    batched = jax.vmap(rollout, in_axes=(None, 0, 0))

    def evaluate(mx, genomes: jax.Array, starts: Start) -> Summary:
        p, k = genomes.shape[0], starts.qpos.shape[0]
        g = jnp.repeat(genomes, k, axis=0)
        s = jax.tree.map(lambda x: jnp.tile(x, (p,) + (1,) * (x.ndim - 1)), starts)
        if sharding is not None:
            g = jax.lax.with_sharding_constraint(g, sharding)
            s = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, sharding), s)
        out = batched(mx, g, s)
        return jax.tree.map(lambda x: x.reshape((p, k) + x.shape[1:]), out)

    return evaluate
