"""The episode's rules: eq (9)'s reward, falls, the goal, blow-ups, the feet on the step.

``Rules`` holds what the rules need of a world and config; its methods are pure JAX
functions of one episode (vmap them for a batch), and every engine runs them: the MJX
scan, and natively the numba kernel generated from them (``quadstep.engines.codegen``).
The engines call them in this order each control step i, on what the physics reports
*before* step i is integrated (sensors, sites and contacts one substep behind the state,
as ``mj_step`` and ``mjx.step`` leave them):

    contacts -> update -> (controller, physics step) -> mark_unstable (``sane``)

and ``summary`` at the end.

An episode runs until the torso tilts past ``fitness.tilt_limit_deg`` (fallen), the
physics blows up (unstable) or the time is up; with ``fitness.at_goal="end"`` also until
the torso is within the goal radius.  The arrival earns the cap for this and every
remaining step at once, and from it on the outcome is frozen: a later fall or blow-up is
not recorded.  A fall is final too: a blow-up after it is not recorded, the episode keeps
the fitness it had when it fell.  So ``update`` changes nothing once an episode is not
``running``, and an engine may stop stepping it.  With "continue", eq (9) and the fall
and blow-up rules run to the end of the episode, the goal's arrival only noted.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from quadstep import constants as C
from quadstep.model import controller, fitness

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World

MAX_SPEED = 100.0
"""Largest sane |qvel| (m/s or rad/s); beyond it the integration has blown up."""
MAX_EXTENT = 50.0
"""Largest sane distance of the torso from the origin (m)."""


class Tally(NamedTuple):
    """An episode's bookkeeping, carried from step to step (scalars; (4,) per leg).

    fitness: E so far.  alive: not fallen and not unstable (frozen from the arrival on
    with at_goal="end").  reached, unstable: as in ``Summary``.  last_distance,
    min_distance (m): up to the last step the episode ran.  crossed (4,): each foot has
    been beyond the step's face.  steps_to_goal, foot_on_step (4,): step indices, -1 for
    never.
    """

    fitness: jax.Array
    alive: jax.Array
    reached: jax.Array
    unstable: jax.Array
    last_distance: jax.Array
    min_distance: jax.Array
    crossed: jax.Array
    steps_to_goal: jax.Array
    foot_on_step: jax.Array


class Summary(NamedTuple):
    """An episode's outcome (scalars; (4,) for foot_on_step).

    Every field describes the episode up to its end (with at_goal="end", nothing after the
    arrival changes any of them).  fitness: E of eq (9).  final_distance: torso-goal
    distance when the episode ended (m).  min_distance: the smallest torso-goal distance up
    to the end (m).  reached: the torso came within the goal radius.  fallen: tilted past
    the limit before reaching the goal ("continue": at any time).  unstable: the physics
    went non-finite or past sane bounds (``sane``) before the episode ended; the episode
    stopped there and scores 0, the worst E.  crossed: every foot has been beyond the
    step's face before the end.  steps_to_goal, steps_to_cross: step index (-1: never).
    foot_on_step: step index when each foot first touched the top of the step (-1: never),
    (4,).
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


class Feet(NamedTuple):
    """What each foot touches, (4,) bool each: the floor; the terrain (the step, a stair,
    the ramp); the terrain's top (a contact point within a quarter of the foot's radius of
    the top's height)."""

    on_floor: jax.Array
    on_step: jax.Array
    on_top: jax.Array


def sane(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """The state (qpos (nq,), qvel (nv,)) is finite and within bounds a walking creature
    can reach: bool ()."""
    finite = jnp.isfinite(qpos).all(axis=-1) & jnp.isfinite(qvel).all(axis=-1)
    bounded = (jnp.abs(qvel).max(axis=-1) < MAX_SPEED) & (jnp.abs(qpos[..., :3]).max(axis=-1) < MAX_EXTENT)
    return finite & bounded


class Rules:
    """The episode rules of one world and config (module docstring)."""

    def __init__(self, world: World, cfg: Config):
        self.fcfg = cfg.fitness
        self.feet = tuple(int(g) for g in world.foot_geoms)
        self.floor = int(world.ids(mujoco.mjtObj.mjOBJ_GEOM, [C.FLOOR_GEOM])[0])
        self.terrain_geoms = tuple(int(g) for g in world.terrain_geoms)  # the step, and stairs or a ramp
        self.goal_xy = world.goal[:2]
        self.step_x = world.cfg.step_x
        self.foot_r = float(world.model.geom_size[world.foot_geoms[0], 0])
        self.end_at_goal = self.fcfg.at_goal == "end"
        self.radius = world.cfg.goal_radius
        self.start_distance = world.start_distance

    def init(self, dtype: Any) -> Tally:
        """The bookkeeping of an episode before its first step (fitness and distances in dtype)."""
        return Tally(
            fitness=jnp.zeros((), dtype),
            alive=jnp.ones((), bool),
            reached=jnp.zeros((), bool),
            unstable=jnp.zeros((), bool),
            last_distance=jnp.full((), self.start_distance, dtype),
            min_distance=jnp.full((), self.start_distance, dtype),
            crossed=jnp.zeros(4, bool),
            steps_to_goal=jnp.full((), -1, jnp.int32),
            foot_on_step=jnp.full(4, -1, jnp.int32),
        )

    def contact(self, geom: jax.Array, dist: jax.Array, pos_z: jax.Array, step_top: jax.Array) -> Feet:
        """Which feet one contact touches with what.

        Args:
          geom (2,): the contact's geom ids (int).  dist: its signed distance (m), <= 0
            touching.  pos_z: its point's height (m).  step_top: the terrain top's height (m).
        """
        touching = dist <= 0.0
        feet = jnp.asarray(self.feet)
        foot = (geom[0] == feet) | (geom[1] == feet)  # (4,)
        with_floor = (geom == self.floor).any() & touching
        with_step = (geom[:, None] == jnp.asarray(self.terrain_geoms)).any() & touching
        top = pos_z > step_top - 0.25 * self.foot_r
        return Feet(foot & with_floor, foot & with_step, foot & with_step & top)

    def feet_of(self, geom: jax.Array, dist: jax.Array, pos_z: jax.Array, step_top: jax.Array,
                valid: jax.Array | None = None) -> Feet:  # fmt: skip
        """``contact`` of every contact slot (geom (n, 2), dist (n,), pos_z (n,); valid (n,):
        the slots that hold a contact, None for all), and-ed over them."""
        per = jax.vmap(self.contact, in_axes=(0, 0, 0, None))(geom, dist, pos_z, step_top)
        if valid is not None:
            per = Feet(*(f & valid[:, None] for f in per))
        return Feet(*(f.any(axis=0) for f in per))

    def update(
        self,
        t: Tally,
        obs: controller.Observation,
        foot_xyz: jax.Array,
        on_top: jax.Array,
        i: jax.Array,
        n_steps: Any,
        step_x: Any = None,
    ) -> tuple[Tally, jax.Array, jax.Array]:
        """Score control step i (of n_steps) and advance the bookkeeping.

        Args:
          t: the bookkeeping so far.  obs: the sensors.  foot_xyz (4, 3): foot sites (m).
          on_top (4,): the feet touching the terrain's top (``Feet.on_top``).
          step_x: the episode's first face (m), () (a drawn terrain); None: the world's.

        Returns:
          (new bookkeeping, the reward credited at this step, active: the episode was still
          running at this state).
        """
        fcfg = self.fcfg
        to_goal = jnp.asarray(self.goal_xy, obs.pos.dtype) - obs.pos[..., :2]
        dist = jnp.hypot(to_goal[..., 0], to_goal[..., 1])
        cos_a = fitness.heading_cos(obs.heading[..., :2], to_goal)

        # Is the episode still running at this state?  (t.unstable: the physics blew up at an
        # earlier step.)  With at_goal="end" an episode that reached the goal is over.
        ended = self._ended(t)
        upright = obs.up_z >= fcfg.min_up_z
        running = t.alive & ~ended
        alive = jnp.where(ended, t.alive, t.alive & ~t.unstable & upright)
        active = running & alive
        reached_now = active & (dist < self.radius) & ~t.reached
        r = jnp.where(active, fitness.step_reward(fcfg, dist, cos_a), 0.0)
        if self.end_at_goal:  # this step and every one after it earn the cap
            r = jnp.where(reached_now, fcfg.cap * (n_steps - i).astype(r.dtype), r)

        beyond = (self.step_x if step_x is None else step_x) + self.foot_r
        crossed = t.crossed | (active & (foot_xyz[..., 0] > beyond))
        first_top = (t.foot_on_step < 0) & on_top & active
        new = Tally(
            fitness=t.fitness + r,
            alive=alive,
            reached=t.reached | reached_now,
            unstable=t.unstable,
            last_distance=jnp.where(active, dist, t.last_distance),
            min_distance=jnp.where(active, jnp.minimum(t.min_distance, dist), t.min_distance),
            crossed=crossed,
            steps_to_goal=jnp.where(reached_now, i, t.steps_to_goal),
            foot_on_step=jnp.where(first_top, i, t.foot_on_step),
        )
        return new, r, active

    def _ended(self, t: Tally) -> jax.Array:
        """The episode has ended at the goal (at_goal="end"), bool ()."""
        return t.reached & self.end_at_goal

    def running(self, t: Tally) -> jax.Array:
        """bool (): the episode's physics still matters: it has not fallen, blown up or
        (at_goal="end") arrived.  Read after ``update``: the physics step that follows
        counts only for running episodes."""
        return t.alive & ~self._ended(t)

    def mark_unstable(self, t: Tally, blew_up: jax.Array) -> Tally:
        """The physics step just taken left the state not ``sane``: recorded only for a
        ``running`` episode (a blow-up after a fall or an arrival is not: the episode had
        ended, its fitness and success are those of the fall or the arrival)."""
        return t._replace(unstable=t.unstable | (blew_up & self.running(t)))

    def summary(self, t: Tally) -> Summary:
        """The episode's outcome from its final bookkeeping."""
        crossed_all = t.crossed.all(axis=-1)
        return Summary(
            fitness=jnp.where(t.unstable, 0.0, t.fitness),
            final_distance=t.last_distance,
            min_distance=t.min_distance,
            reached=t.reached,
            fallen=~t.alive & ~t.unstable & ~self._ended(t),
            unstable=t.unstable,
            crossed=crossed_all,
            steps_to_goal=t.steps_to_goal,
            steps_to_cross=jnp.where(crossed_all, t.foot_on_step.max(axis=-1), -1),
            foot_on_step=t.foot_on_step,
        )
