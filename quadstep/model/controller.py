"""The controller: sensors -> ANN -> (Feed, b) -> CPG -> joint targets.

One call of ``step`` is one control step.  The ANN inputs (section 3.2) are read
from the MJCF's torso sensors and scaled into [-1, 1], the range in which the
T = 0.2 sigmoid responds to small weights (scales in ``ann.ANNConfig``):

    0  goal distance  D / D0, clipped to [0, 1] (D0: the start's distance)
    1  goal angle     atan2(y, x) of the goal in the torso frame / angle_scale,
                      clipped (angle_scale 90 deg: a goal 10 deg off reads 0.11)
    2  step distance  (x_step - x_torso) / step_scale, clipped; < 0 past the face
                      (step_scale 0.5 m, about a body length: the input moves
                      most while the legs are at the step)
    3-6 joint-1 angle of FL, FR, HL, HR / its range limit (50 deg)

and, after them, the optional inputs ``ann.inputs`` names (``sense``), what a real robot
could measure: the torso's pitch, a contact switch per foot, and the height of the ground
ahead (a rangefinder's), each from the state and the episode's terrain.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadstep import constants as C
from quadstep.model import ann, cpg, terrain
from quadstep.model.world import World

CONTACT_MARGIN = 0.005
"""A foot "touches" (the "contacts" input) within this of the ground below it, beyond its
radius (m): the travel of a contact switch."""


class Observation(NamedTuple):
    """What the torso's sensors report (all from one sensordata vector).

    goal_local (3,): goal in the torso frame (m).  step_dx: torso x minus step
    face x (m).  j1 (4,): joint-1 angles (rad).  up_z: z of the torso's up axis.
    pos (3,): torso position (m).  heading (3,): torso x axis, world frame.
    """

    goal_local: jax.Array
    step_dx: jax.Array
    j1: jax.Array
    up_z: jax.Array
    pos: jax.Array
    heading: jax.Array


def observe(world: World, sensordata: jax.Array) -> Observation:
    """The sensors of one episode (nsensordata,) or of a batch (..., nsensordata)."""
    s = world.sensor
    return Observation(
        goal_local=sensordata[..., s[C.SENSOR_GOAL]],
        step_dx=sensordata[..., s[C.SENSOR_STEP]][..., 0],
        j1=jnp.stack([sensordata[..., int(i)] for i in world.j1_sensors], axis=-1),
        up_z=sensordata[..., s[C.SENSOR_UP]][..., 2],
        pos=sensordata[..., s[C.SENSOR_POS]],
        heading=sensordata[..., s[C.SENSOR_HEADING]],
    )


def ann_inputs(world: World, cfg: ann.ANNConfig, obs: Observation) -> jax.Array:
    """The 7 scaled ANN inputs (see the module docstring), (..., 7)."""
    d0 = world.start_distance
    goal_xy = obs.goal_local[..., :2]
    angle = jnp.arctan2(goal_xy[..., 1], goal_xy[..., 0])
    scalars = [
        jnp.clip(jnp.hypot(goal_xy[..., 0], goal_xy[..., 1]) / d0, 0.0, 1.0),
        jnp.clip(angle / math.radians(cfg.angle_scale_deg), -1.0, 1.0),
        jnp.clip(-obs.step_dx / cfg.step_scale, -1.0, 1.0),
    ]
    j1 = obs.j1 / jnp.asarray(world.j1_limit, obs.j1.dtype)
    return jnp.concatenate([jnp.stack(scalars, axis=-1), j1], axis=-1)


def sense(
    world: World,
    cfg: ann.ANNConfig,
    obs: Observation,
    foot_xyz: jax.Array,
    drawn: terrain.TerrainParams | None = None,
) -> jax.Array | None:
    """The optional inputs ``cfg.inputs`` names, (..., n_in - 7), or None for none.

    Args:
      obs: the sensors.  foot_xyz (..., 4, 3): the foot sites (m).
      drawn: the episode's terrain (params (...,)), None for the world's.

    "pitch": the torso's x axis' z / sin(pitch_scale_deg), clipped to [-1, 1] (nose up > 0).
    "contacts" (4): 1 where a foot is within its radius + ``CONTACT_MARGIN`` of the ground
    below it, else 0.  "ground_ahead": the ground's height ``cfg.ahead`` m ahead of the
    torso (along its heading) less the height below it, over leg B, clipped to [-1, 1].
    """
    names = cfg.extra_inputs
    if not names:
        return None
    parts = []
    if "pitch" in names:
        parts.append(jnp.clip(obs.heading[..., 2:3] / math.sin(math.radians(cfg.pitch_scale_deg)), -1.0, 1.0))
    if "contacts" in names:
        ground = terrain.ground_height(world, drawn, foot_xyz[..., 0], foot_xyz[..., 1], jnp)
        foot_r = float(world.model.geom_size[world.foot_geoms[0], 0])
        parts.append((foot_xyz[..., 2] - ground < foot_r + CONTACT_MARGIN).astype(foot_xyz.dtype))
    if "ground_ahead" in names:
        hx, hy = obs.heading[..., 0], obs.heading[..., 1]
        norm = jnp.maximum(jnp.hypot(hx, hy), 1e-6)
        px = obs.pos[..., 0:1] + cfg.ahead * (hx / norm)[..., None]
        py = obs.pos[..., 1:2] + cfg.ahead * (hy / norm)[..., None]
        ahead = terrain.ground_height(world, drawn, px, py, jnp)
        below = terrain.ground_height(world, drawn, obs.pos[..., 0:1], obs.pos[..., 1:2], jnp)
        parts.append(jnp.clip((ahead - below) / world.leg_b_length, -1.0, 1.0))
    return jnp.concatenate([a.astype(obs.pos.dtype) for a in parts], axis=-1)


def step(
    world: World,
    ann_cfg: ann.ANNConfig,
    cpg_cfg: cpg.CPGConfig,
    params: ann.ANNParams,
    cpg_state: cpg.CPGState,
    obs: Observation,
    extra: jax.Array | None = None,
) -> tuple[cpg.CPGState, jax.Array, jax.Array]:
    """One control step of one episode.

    extra: the optional inputs (..., n_in - 7) (``sense``), or None for the paper's seven.

    Returns:
      new CPG state; ctrl (..., 12), target angles (rad) clipped to the actuator
      ranges; and the ANN outputs (..., 16) for analysis.
    """
    inputs = ann_inputs(world, ann_cfg, obs)
    if extra is not None:
        inputs = jnp.concatenate([inputs, extra], axis=-1)
    out = ann.forward(ann_cfg, params, inputs)
    feed, b = ann.cpg_params(out)
    cpg_state = cpg.step(cpg_cfg, cpg_state, feed, b, world.cfg.timestep)
    lo, hi = world.model.actuator_ctrlrange.T.astype(out.dtype)
    ctrl = jnp.clip(cpg.targets(cpg_cfg, cpg_state), lo, hi)
    return cpg_state, ctrl, out
