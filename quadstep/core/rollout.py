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

import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from quadstep import constants as C
from quadstep.core import ann, controller, cpg, fitness, terrain
from quadstep.core.world import World

if TYPE_CHECKING:
    from quadstep._mjx import mjx
    from quadstep.core.config import Config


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
      "qNN" (the NN-th percentile, e.g. "q25").  "min" by default: a genome is
      worth its worst start, so evolution is paid for gaits that work from every
      start (with "mean", one lucky start carries three failures; seed 0's
      champion then succeeded from 23 of 32 held-out starts, with "min" 32 of 32).
    engine: what runs a generation's episodes (``ENGINES``): "mjx" (the compiled
      MJX scan, the engine on accelerators), "native" (``mujoco.batch`` with the
      controller where ``native_controller`` puts it: the faster one on CPU)
      or "auto" (native on a CPU, mjx on a GPU or TPU).
    native_controller: where the native engine runs the controller and the episode rules
      (``NATIVE_CONTROLLERS``): "threads" (compiled into MuJoCo's control callback, in
      the batch's threads: ``quadstep.core.native_threads``), "numpy" (NumPy over the
      batch between steps: ``quadstep.core.native_rollout``) or "auto" (threads, but
      numpy for the optional ANN inputs ``ann.inputs``, which only it runs).  The same
      equations; threads runs them in float64 (numpy in float32, as MJX), and about 1.5x
      as fast a generation on 2 cores (``docs/performance.md``).
    random_terrain: draw every start's terrain (``quadstep.core.terrain``: the height
      ratio uniform in [height_min, height_max], the first face's x uniform in
      world.step_x +- step_x_noise) instead of the world's one; the rest of the terrain
      (its kind, stairs, run, slope) is the world's.
    height_min, height_max: the drawn height ratio's range (x leg B; stairs: each rise).
    step_x_noise: the drawn face's offset from world.step_x, uniform in +-this (m).
    """

    episode_seconds: float = 15.0
    n_starts: int = 4
    cpg_init_scale: float = 0.5
    yaw_noise_deg: float = 5.0
    pos_noise: float = 0.02
    joint_noise_deg: float = 2.0
    aggregate: str = "min"
    engine: str = "auto"
    native_controller: str = "auto"
    random_terrain: bool = False
    height_min: float = 0.1
    height_max: float = 0.45
    step_x_noise: float = 0.15

    def check(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"rollout.engine={self.engine!r}: choose one of {', '.join(ENGINES)}")
        if self.native_controller not in NATIVE_CONTROLLERS:
            raise ValueError(
                f"rollout.native_controller={self.native_controller!r}: choose one of {', '.join(NATIVE_CONTROLLERS)}"
            )
        for name in (
            "episode_seconds", "cpg_init_scale", "yaw_noise_deg", "pos_noise", "joint_noise_deg",
            "height_min", "height_max", "step_x_noise",
        ):  # fmt: skip
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"rollout.{name}={getattr(self, name)} must be a finite number")
        if self.random_terrain and not (0 < self.height_min <= self.height_max and self.step_x_noise >= 0):
            raise ValueError(
                f"rollout.height_min={self.height_min}, height_max={self.height_max}, "
                f"step_x_noise={self.step_x_noise}: random terrain needs 0 < height_min <= height_max "
                "and step_x_noise >= 0"
            )
        if not self.episode_seconds > 0:
            raise ValueError(f"rollout.episode_seconds={self.episode_seconds} must be > 0")
        if self.n_starts < 1:
            raise ValueError(f"rollout.n_starts={self.n_starts} must be >= 1")
        if self.aggregate in ("mean", "min"):
            return
        q = re.fullmatch(r"q([0-9]{1,3})", self.aggregate)
        if q is None or int(q[1]) > 100:
            raise ValueError(
                f"rollout.aggregate={self.aggregate!r}: choose 'mean', 'min' or 'qNN', the NN-th "
                "percentile, NN an integer from 0 to 100 (e.g. 'q25')"
            )


ENGINES = ("auto", "mjx", "native")
"""Values of ``rollout.engine``."""
NATIVE_CONTROLLERS = ("auto", "threads", "numpy")
"""Values of ``rollout.native_controller``."""


def resolve_engine(engine: str) -> str:
    """The engine "auto" stands for on this process's JAX backend: "native" on a CPU
    (where ``python -m quadstep.bench`` measures it faster), "mjx" elsewhere."""
    if engine != "auto":
        return engine
    return "native" if jax.default_backend() == "cpu" else "mjx"


def n_steps(cfg: Config) -> int:
    """Physics steps of one episode (episode_seconds / timestep, at least 1)."""
    return max(1, round(cfg.rollout.episode_seconds / cfg.world.timestep))


def env_steps_per_generation(cfg: Config) -> int:
    """The training env-steps of one generation: population x starts x ``n_steps`` (the
    stop's validation checks not counted)."""
    return cfg.ga.population * cfg.rollout.n_starts * n_steps(cfg)


class Start(NamedTuple):
    """One randomised start: qpos (nq,), the CPG state (8, 2) x2, and the episode's own
    terrain (``terrain.TerrainParams`` of scalars) or None for the world's."""

    qpos: jax.Array
    cpg: cpg.CPGState
    terrain: terrain.TerrainParams | None = None


TERRAIN_KEY = 2
"""``fold_in`` tag of a start set's key for its terrains: a set's starts are what they were
before terrains were drawn, and its terrains are its own (held-out starts, held-out
terrains).  Not 1: ``evolve.run_starts`` folds 1 into the validation key for the
confirmation starts."""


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
    if not r.random_terrain:
        return Start(qpos, cpgs)
    k_terrain = jax.random.fold_in(key, TERRAIN_KEY)
    return Start(qpos, cpgs, terrain.sample(k_terrain, world.cfg, r, n))


class Summary(NamedTuple):
    """Per-episode results (scalars per rollout; (4,) for the per-leg fields).

    An episode ends at a fall, at unstable physics, at the time limit, or (with
    ``fitness.at_goal="end"``, the default) when the torso reaches the goal; every
    field describes the episode up to its end, so with "end" nothing after the
    arrival (tipping over, physics blowing up) changes any of them.

    fitness: E of eq (9) (with "end": the cap for every step from the arrival
    on).  final_distance: torso-goal distance when the episode ended (m).
    min_distance: the smallest torso-goal distance up to the end (m).  reached:
    the torso came within the goal radius.  fallen: tilted past the limit
    before reaching the goal ("continue": at any time).  unstable: the physics
    went non-finite or past sane bounds (``sane``) before the episode ended; the
    episode stopped there and scores 0, the worst E.  crossed: every foot has
    been beyond the step's face before the end.  steps_to_goal, steps_to_cross:
    step index (-1: never).  foot_on_step: step index when each foot first
    touched the top of the step (-1: never), (4,).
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


def step_record(
    obs: controller.Observation,
    ctrl: jax.Array,
    cpg_state: cpg.CPGState,
    ann_out: jax.Array,
    reward: jax.Array,
    active: jax.Array,
    foot_xyz: jax.Array,
    on_floor: jax.Array,
    on_step: jax.Array,
) -> dict[str, jax.Array]:
    """One step's ``Trajectory`` fields but the two qpos ones (each engine holds its own state).

    cpg_state: the CPGs before this step's update (their outputs drove ``ctrl``);
    ann_out: the ANN's outputs (16,), Feed and b of eq (8).
    """
    feed, b = ann.cpg_params(ann_out)
    return dict(
        pos=obs.pos,
        heading=obs.heading,
        up_z=obs.up_z,
        ctrl=ctrl,
        cpg_y=cpg.output(cpg_state),
        feed=feed,
        b=b,
        reward=reward,
        active=active,
        foot_pos=foot_xyz,
        contact_floor=on_floor,
        contact_step=on_step,
    )


def pair_up(genomes: Any, starts: Start, xp: Any = jnp) -> tuple[Any, Start]:
    """Every genome from every start, as one flat batch: genomes (P, G) and K starts
    -> (genomes (P*K, G), starts with leading axis P*K), genome-major (episode p*K + k is
    genome p from start k).  xp: ``jax.numpy`` or ``numpy``."""
    p, k = genomes.shape[0], starts.qpos.shape[0]
    flat_starts = jax.tree.map(lambda x: xp.tile(xp.asarray(x), (p,) + (1,) * (xp.ndim(x) - 1)), starts)
    return xp.repeat(genomes, k, axis=0), flat_starts


def unpair(tree: Any, p: int, k: int) -> Any:
    """A pytree of per-episode arrays (P*K, ...) from ``pair_up``'s batch as (P, K, ...)."""
    return jax.tree.map(lambda x: x.reshape((p, k) + x.shape[1:]), tree)


class Episode(NamedTuple):
    """Per-episode bookkeeping carried from step to step (scalars; (4,) per leg).

    The episode rules (eq 9's reward, fall / goal / unstable termination, the
    feet's crossing and first touch of the step's top) live in ``EpisodeRules``,
    which the MJX scan and the native MuJoCo loop (``quadstep.native``) both call.

    fitness: E so far.  alive: not fallen and not unstable (frozen from the
    arrival on with at_goal="end").  reached, unstable: as in ``Summary``.
    last_distance, min_distance (m): up to the last step the episode ran.
    crossed (4,): each foot has been beyond the step's face.  steps_to_goal,
    foot_on_step (4,): step indices, -1 for never.
    """

    fitness: jax.Array
    alive: jax.Array
    reached: jax.Array
    unstable: jax.Array
    last_distance: jax.Array
    min_distance: jax.Array
    crossed: jax.Array  # (4,) bool
    steps_to_goal: jax.Array
    foot_on_step: jax.Array  # (4,) int


class _Carry(NamedTuple):
    data: mjx.Data
    cpg: cpg.CPGState
    episode: Episode


MAX_SPEED = 100.0
"""Largest sane |qvel| (m/s or rad/s); beyond it the integration has blown up."""
MAX_EXTENT = 50.0
"""Largest sane distance of the torso from the origin (m)."""


def sane(qpos: Any, qvel: Any, xp: Any = jnp) -> Any:
    """The state is finite and within bounds a walking creature can reach.

    Args:
      qpos (..., nq), qvel (..., nv): one state or a batch of them.
      xp: the array module, ``jax.numpy`` (MJX) or ``numpy`` (native MuJoCo).

    Returns:
      bool (...).
    """
    finite = xp.isfinite(qpos).all(axis=-1) & xp.isfinite(qvel).all(axis=-1)
    bounded = (xp.abs(qvel).max(axis=-1) < MAX_SPEED) & (xp.abs(qpos[..., :3]).max(axis=-1) < MAX_EXTENT)
    return finite & bounded


class EpisodeRules:
    """The episode's rules as pure functions of what the physics reports.

    Built once per world and config (and array module ``xp``); the methods are
    pure functions of one episode (vmap them for a batch) or, with leading batch
    axes on every array, of a batch (the native engine, ``xp=numpy``).  Both engines call them in the same order
    each control step i, on the state the physics reports *before* step i is
    integrated (sensors, sites and contacts one substep behind the state, as
    ``mj_step`` and ``mjx.step`` leave them):

        contacts -> update -> (controller, physics step) -> mark_unstable

    and ``summary`` at the end.

    An episode runs until the torso tilts past ``fitness.tilt_limit_deg`` (fallen),
    the physics blows up (unstable) or the time is up; with ``fitness.at_goal="end"``
    also until the torso is within the goal radius.  From that arrival on the
    outcome is frozen: every remaining step earns the cap, and a later fall or
    blow-up is not recorded.  A fall is final too: a blow-up after it is not
    recorded, the episode keeps the fitness it had when it fell.  So once an
    episode is not ``running`` the rules no longer look at its physics (MJX steps
    it on; the native engine stops stepping it).  With "continue", eq (9) and the fall and blow-up rules
    run to the end of the episode, the goal's arrival only noted (``reached``).
    """

    def __init__(self, world: World, cfg: Config, xp: Any = jnp):
        self.xp = xp
        self.fcfg = cfg.fitness
        self.feet = xp.asarray(world.foot_geoms)
        self.floor = int(world.ids(mujoco.mjtObj.mjOBJ_GEOM, [C.FLOOR_GEOM])[0])
        self.terrain_geoms = xp.asarray(world.terrain_geoms)  # the step, and stairs or a ramp
        self.foot_sites = world.ids(mujoco.mjtObj.mjOBJ_SITE, C.FOOT_SITES)
        self.goal_xy = xp.asarray(world.goal[:2], xp.float32)
        self.step_x = world.cfg.step_x
        self.foot_r = float(world.model.geom_size[world.foot_geoms[0], 0])
        self.step_top = world.step_height
        self.end_at_goal = self.fcfg.at_goal == "end"
        self.radius = world.cfg.goal_radius
        self.start_distance = world.start_distance

    def init(self, dtype: Any, shape: tuple[int, ...] = ()) -> Episode:
        """The bookkeeping of an episode (or of a batch of ``shape``) before its first
        step (fitness and distances in ``dtype``)."""
        xp = self.xp
        return Episode(
            fitness=xp.zeros(shape, dtype),
            alive=xp.ones(shape, bool),
            reached=xp.zeros(shape, bool),
            unstable=xp.zeros(shape, bool),
            last_distance=xp.full(shape, self.start_distance, dtype),
            min_distance=xp.full(shape, self.start_distance, dtype),
            crossed=xp.zeros(shape + (4,), bool),
            steps_to_goal=xp.full(shape, -1, xp.int32),
            foot_on_step=xp.full(shape + (4,), -1, xp.int32),
        )

    def contacts(
        self, geom: jax.Array, dist: jax.Array, pos: jax.Array, step_top: Any = None
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Which feet touch what, from the contact slots the physics filled.

        Args:
          geom (ncon, 2): each slot's geom ids (read every step: with MJX's
            ``max_contact_points`` the slots hold the deepest contacts, not fixed pairs).
          dist (ncon,): signed distance (m), <= 0 touching.  pos (ncon, 3): contact point (m).
          step_top: the episode's top height (m), () (a drawn terrain); None: the world's.

        Returns:
          (on_floor, on_step, on_step_top), each (4,) bool per foot: touching the
          floor, touching the terrain (the step, a stair, the ramp), touching the top
          (the contact point within a quarter of the foot's radius of the top's height).
        """
        touching = dist <= 0.0
        step_top = self.step_top if step_top is None else step_top
        top = pos[:, 2] > step_top - 0.25 * self.foot_r
        foot = (geom[:, :1] == self.feet) | (geom[:, 1:] == self.feet)  # (ncon, 4)
        with_floor = ((geom == self.floor).any(axis=1) & touching)[:, None] & foot
        on_terrain = (geom[:, :, None] == self.terrain_geoms).any(axis=(1, 2))
        with_step = (on_terrain & touching)[:, None] & foot
        return with_floor.any(axis=0), with_step.any(axis=0), (with_step & top[:, None]).any(axis=0)

    def update(
        self,
        ep: Episode,
        obs: controller.Observation,
        foot_xyz: jax.Array,
        foot_step_top: jax.Array,
        i: jax.Array,
        step_x: Any = None,
    ) -> tuple[Episode, jax.Array, jax.Array]:
        """Score control step i (int32) and advance the bookkeeping.

        Args:
          ep: the bookkeeping so far.
          obs: the sensors.  foot_xyz (4, 3): foot sites (m).  foot_step_top (4,).
          step_x: the episode's first face (m), () (a drawn terrain); None: the world's.

        Returns:
          (new bookkeeping, reward r of eq 9 for this step, active: the episode
          was still running at this state).
        """
        fcfg, xp = self.fcfg, self.xp
        to_goal = self.goal_xy - obs.pos[..., :2]
        dist = xp.hypot(to_goal[..., 0], to_goal[..., 1])
        cos_a = fitness.heading_cos(obs.heading[..., :2], to_goal, xp)

        # Is the episode still running at this state?  (ep.unstable: the physics
        # blew up at an earlier step and has been frozen since.)  With at_goal="end"
        # an episode that reached the goal is over: its outcome is frozen, so what the
        # physics does after the arrival (tipping over, blowing up) changes nothing.
        ended = self._ended(ep)
        upright = obs.up_z >= fcfg.min_up_z
        running = ep.alive & ~ended
        alive = xp.where(ended, ep.alive, ep.alive & ~ep.unstable & upright)
        active = running & alive
        reached_now = active & (dist < self.radius) & ~ep.reached
        reached = ep.reached | reached_now
        r = xp.where(active, fitness.step_reward(fcfg, dist, cos_a, xp), 0.0)
        if self.end_at_goal:
            # alive is True from the arrival on: every remaining step earns the cap
            r = xp.where(reached & alive, fcfg.cap, r)

        # Feet: beyond the step face; first touch of the step's top.
        beyond = self.step_x + self.foot_r if step_x is None else xp.asarray(step_x)[..., None] + self.foot_r
        crossed = ep.crossed | (active[..., None] & (foot_xyz[..., 0] > beyond))
        first_top = (ep.foot_on_step < 0) & foot_step_top & active[..., None]
        new = Episode(
            fitness=ep.fitness + r,
            alive=alive,
            reached=reached,
            unstable=ep.unstable,
            last_distance=xp.where(active, dist, ep.last_distance),
            min_distance=xp.where(active, xp.minimum(ep.min_distance, dist), ep.min_distance),
            crossed=crossed,
            steps_to_goal=xp.where(reached_now, i, ep.steps_to_goal),
            foot_on_step=xp.where(first_top, i, ep.foot_on_step),
        )
        return new, r, active

    def _ended(self, ep: Episode) -> jax.Array:
        """The episode has ended at the goal (at_goal="end"), bool ()."""
        return ep.reached & self.end_at_goal

    def running(self, ep: Episode) -> jax.Array:
        """bool (): the episode's physics still matters: it has not fallen, blown up or
        (at_goal="end") arrived.  Read after ``update``: the physics step that follows
        counts only for running episodes."""
        return ep.alive & ~self._ended(ep)

    def mark_unstable(self, ep: Episode, blew_up: jax.Array) -> Episode:
        """The physics step just taken was discarded as unstable (``sane``).

        Recorded only for a ``running`` episode: a blow-up after a fall, or (at_goal="end")
        after the goal was reached (including the step taken from the arrival's state),
        is not: the episode had ended, its fitness and success are those of the fall or
        the arrival.
        """
        return ep._replace(unstable=ep.unstable | (blew_up & self.running(ep)))

    def summary(self, ep: Episode) -> Summary:
        """The episode's (or a batch's) outcome from its final bookkeeping."""
        xp = self.xp
        crossed_all = ep.crossed.all(axis=-1)
        return Summary(
            fitness=xp.where(ep.unstable, 0.0, ep.fitness),
            final_distance=ep.last_distance,
            min_distance=ep.min_distance,
            reached=ep.reached,
            fallen=~ep.alive & ~ep.unstable & ~self._ended(ep),
            unstable=ep.unstable,
            crossed=crossed_all,
            steps_to_goal=ep.steps_to_goal,
            steps_to_cross=xp.where(crossed_all, ep.foot_on_step.max(axis=-1), -1),
            foot_on_step=ep.foot_on_step,
        )


def make_rollout(world: World, cfg: Config, record: bool = False) -> Callable[..., Any]:
    """Build ``rollout(mx, genome, start) -> Summary`` (or ``(Summary, Trajectory)``).

    mx is the mjx.Model (``mjx.put_model(world.model)``), passed as an argument so
    that it is not baked into the compiled code.  The function is pure and not
    jitted: vmap and jit it where it is used.
    """
    from quadstep import _mjx  # here: the native engine never needs MJX (an import of ~1 s)
    from quadstep._mjx import mjx

    steps = n_steps(cfg)
    mx0 = _mjx.put_model(world.model)
    template = _mjx.make_data(mx0)
    rules = EpisodeRules(world, cfg)

    def rollout(mx, genome: jax.Array, start: Start):
        params = ann.unflatten(cfg.ann, genome)
        dtype = template.qpos.dtype
        step_x = step_top = None
        if start.terrain is not None:  # this episode's own terrain: new values of the model's fields
            mx = terrain.apply(mx, world, start.terrain)
            step_x, step_top = start.terrain.face_x, terrain.top(world, start.terrain, jnp)
        data = template.replace(qpos=start.qpos.astype(dtype))
        data = mjx.forward(mx, data)
        carry0 = _Carry(data=data, cpg=start.cpg, episode=rules.init(dtype))

        def body(c: _Carry, i):
            d = c.data
            obs = controller.observe(world, d.sensordata)
            contact = d._impl.contact
            on_floor, on_step, foot_step_top = rules.contacts(
                contact.geom, contact.dist, contact.pos, step_top
            )
            foot_xyz = d.site_xpos[rules.foot_sites]
            ep, r, active = rules.update(c.episode, obs, foot_xyz, foot_step_top, i, step_x)

            extra = controller.sense(world, cfg.ann, obs, foot_xyz, start.terrain)
            cpg_state, ctrl, out = controller.step(world, cfg.ann, cfg.cpg, params, c.cpg, obs, extra=extra)
            nd = mjx.step(mx, d.replace(ctrl=ctrl.astype(dtype)))
            # Unstable physics is contained: a step that leaves the state non-finite
            # or past sane bounds is discarded, and the episode stops there.
            blew_up = ~sane(nd.qpos, nd.qvel)
            nd = jax.tree.map(lambda new, old: jnp.where(blew_up, old, new), nd, d)
            new = _Carry(data=nd, cpg=cpg_state, episode=rules.mark_unstable(ep, blew_up))
            if not record:
                return new, None
            rec = Trajectory(
                **step_record(obs, ctrl, c.cpg, out, r, active, foot_xyz, on_floor, on_step),
                qpos_joints=d.qpos[7:],
                qpos=d.qpos,
            )
            return new, rec

        final, traj = jax.lax.scan(body, carry0, jnp.arange(steps, dtype=jnp.int32))
        summary = rules.summary(final.episode)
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


def make_evaluate(world: World, cfg: Config, sharding: Any = None) -> Callable[..., Summary]:
    """Build ``evaluate(mx, genomes (P, G), starts (K,...)) -> Summary of (P, K)``.

    The P*K episodes run as one vmapped batch; with ``sharding`` (a
    NamedSharding over the batch axis) they are split across devices by
    ``shard_map``: each device scans its own slice, with no communication
    inside the episode loop.  On CPU devices run with ``devices.xla_flags``
    (YNNPACK fusions off): with them the loop's memory grew with every step.
    """
    rollout = make_rollout(world, cfg, record=False)
    batched = jax.vmap(rollout, in_axes=(None, 0, 0))
    if sharding is not None:
        spec = sharding.spec
        # check_vma=False: MJX's solver builds lax.cond branches whose outputs
        # differ only in their varying-manual-axes type, which shard_map's check rejects
        batched = jax.shard_map(
            batched,
            mesh=sharding.mesh,
            in_specs=(jax.sharding.PartitionSpec(), spec, spec),
            out_specs=spec,
            check_vma=False,
        )

    def evaluate(mx, genomes: jax.Array, starts: Start) -> Summary:
        g, s = pair_up(genomes, starts)
        return unpair(batched(mx, g, s), genomes.shape[0], starts.qpos.shape[0])

    return evaluate
