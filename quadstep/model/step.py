"""The one control step every engine runs: the episode rules, then the controller.

``Model(world, cfg).step`` is one control step of one episode: the episode rules
(``quadstep.model.rules``: eq 9's reward, falls, the goal, the feet) on what the physics
reports, then the controller (``quadstep.model.controller``: the ANN and the CPGs) that
sets the joint targets.  It is a pure JAX function of one episode; the MJX engine scans
it, and the native engine runs the numba kernel generated from it (``quadstep.engines``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from quadstep import constants as C
from quadstep.model import ann, controller, cpg, rules, terrain

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World


def record_fields(
    obs: controller.Observation,
    ctrl: jax.Array,
    cpg_before: cpg.CPGState,
    ann_out: jax.Array,
    reward: jax.Array,
    active: jax.Array,
    foot_xyz: jax.Array,
    feet: rules.Feet,
) -> dict[str, jax.Array]:
    """One step's ``Trajectory`` fields but the two qpos ones (each engine holds its own state).

    cpg_before: the CPGs before this step's update (their outputs drove ``ctrl``);
    ann_out: the ANN's outputs (16,), Feed and b of eq (8).
    """
    feed, b = ann.cpg_params(ann_out)
    return dict(
        pos=obs.pos,
        heading=obs.heading,
        up_z=obs.up_z,
        ctrl=ctrl,
        cpg_y=cpg.output(cpg_before),
        feed=feed,
        b=b,
        reward=reward,
        active=active,
        foot_pos=foot_xyz,
        contact_floor=feet.on_floor,
        contact_step=feet.on_step,
    )


class Sensed(NamedTuple):
    """What one control step reads of the physics: sensordata (nsensordata,), the foot
    sites (4, 3) (m) and what the feet touch (``rules.Feet``)."""

    sensordata: jax.Array
    foot_xyz: jax.Array
    feet: rules.Feet


class State(NamedTuple):
    """What an episode carries from step to step: its bookkeeping and its CPGs' state."""

    tally: rules.Tally
    cpg: cpg.CPGState


class Model:
    """The model of one world and config, as pure functions of one episode.

    ``step`` is the control step every engine runs (module docstring); ``sensed`` turns an
    engine's physics readings into its input; ``running``, ``mark_unstable`` and
    ``summary`` are the rules' (``rules.Rules``).
    """

    def __init__(self, world: World, cfg: Config):
        self.world, self.cfg = world, cfg
        self.rules = rules.Rules(world, cfg)
        self.foot_sites = tuple(int(i) for i in world.ids(mujoco.mjtObj.mjOBJ_SITE, C.FOOT_SITES))

    def init(self, cpg_state: cpg.CPGState, dtype: Any) -> State:
        """An episode's state before its first step, its CPGs starting at ``cpg_state``."""
        return State(self.rules.init(dtype), cpg.CPGState(*(jnp.asarray(a, dtype) for a in cpg_state)))

    def step_top(self, drawn: terrain.TerrainParams | None) -> Any:
        """The height of the terrain's top (m): the episode's drawn one, or the world's."""
        return self.world.step_height if drawn is None else terrain.top(self.world, drawn, jnp)

    def sensed(self, sensordata: jax.Array, site_xpos: jax.Array, feet: rules.Feet) -> Sensed:
        """The step's input from the physics: sensordata (nsensordata,), site_xpos (nsite, 3)
        and what the feet touch (``rules.Rules.feet_of`` of the contacts)."""
        return Sensed(sensordata, jnp.stack([site_xpos[i] for i in self.foot_sites]), feet)

    def step(
        self,
        params: ann.ANNParams,
        drawn: terrain.TerrainParams | None,
        state: State,
        sensed: Sensed,
        i: jax.Array,
        steps: Any,
    ) -> tuple[State, jax.Array, dict[str, jax.Array]]:
        """Control step i of ``steps``: the rules, then the controller.

        Args:
          params: the genome's network (``ann.unflatten``).  drawn: the episode's terrain
            (``terrain.TerrainParams`` of scalars), None for the world's.
          state: the episode's state.  sensed: what the physics reports (``sensed``).

        Returns:
          (the new state, ctrl (12,): the joint targets (rad) for the physics step, the
          step's ``Trajectory`` fields but qpos).
        """
        world, cfg = self.world, self.cfg
        obs = controller.observe(world, sensed.sensordata)
        step_x = None if drawn is None else drawn.face_x
        tally, r, active = self.rules.update(
            state.tally, obs, sensed.foot_xyz, sensed.feet.on_top, i, steps, step_x
        )
        extra = controller.sense(world, cfg.ann, obs, sensed.foot_xyz, drawn)
        new_cpg, ctrl, out = controller.step(world, cfg.ann, cfg.cpg, params, state.cpg, obs, extra=extra)
        rec = record_fields(obs, ctrl, state.cpg, out, r, active, sensed.foot_xyz, sensed.feet)
        return State(tally, new_cpg), ctrl, rec

    def running(self, state: State) -> jax.Array:
        return self.rules.running(state.tally)

    def mark_unstable(self, state: State, blew_up: jax.Array) -> State:
        return state._replace(tally=self.rules.mark_unstable(state.tally, blew_up))

    def summary(self, state: State) -> rules.Summary:
        return self.rules.summary(state.tally)
