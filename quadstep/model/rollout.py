"""An episode's settings, its randomised starts and the run's start sets, and what it records.

The run's keys and start sets come from its seed (``run_keys``, ``run_starts``); what an
episode records is a ``Trajectory``; its one control step is ``quadstep.model.step``.

All genomes of a generation are scored from the same K starts (common random numbers):
differences in fitness are differences between genomes, not luck of the draw.  Each
start perturbs the CPGs' initial states and, a little, the pose.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from quadstep import constants
from quadstep.model import cpg, terrain
from quadstep.model.world import World

if TYPE_CHECKING:
    from quadstep.config import Config

ENGINE_CHOICES = ("auto", *constants.ENGINES)
"""Values of ``rollout.engine`` (``quadstep.engines.NAMES`` and "auto")."""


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
    engine: what runs a generation's episodes: "mjx" (the compiled MJX scan, the engine
      on accelerators), "native" (``mujoco.batch`` with the model's step compiled into
      MuJoCo's threads: the faster one on CPU) or "auto" (native on a CPU, mjx on a GPU
      or TPU); ``quadstep.engines``.
    random_terrain: draw every start's terrain (``quadstep.model.terrain``: the height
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
    random_terrain: bool = False
    height_min: float = 0.1
    height_max: float = 0.45
    step_x_noise: float = 0.15

    def check(self) -> None:
        if self.engine not in ENGINE_CHOICES:
            raise ValueError(f"rollout.engine={self.engine!r}: choose one of {', '.join(ENGINE_CHOICES)}")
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
terrains).  Not 1: ``rollout.run_starts`` folds 1 into the validation key for the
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


class Keys(NamedTuple):
    """The run's named keys: init (prior sample), train (generations), heldout
    (success judged on starts that training never saw), validation (the final
    choice of the champion among the last elites; never used for the judgement)."""

    init: jax.Array
    train: jax.Array
    heldout: jax.Array
    validation: jax.Array


def run_keys(seed: int) -> Keys:
    """The run's named keys, split from ``jax.random.key(seed)``."""
    return Keys(*jax.random.split(jax.random.key(seed), 4))


def generation_keys(keys: Keys, generation: int | jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(ask, starts, tell) keys of one generation."""
    k_ask, k_starts, k_tell = jax.random.split(jax.random.fold_in(keys.train, generation), 3)
    return k_ask, k_starts, k_tell


START_SETS = ("training", "heldout", "validation", "confirmation", "robust")
"""The start sets of a run, each from its own key: "training" (a generation's
``rollout.n_starts``), "heldout" (``success.heldout_starts``, the judgement's),
"validation" (``ga.champion_starts``, the champion's choice and the stop at success),
"confirmation" (``ga.confirm_starts``, a second check of a candidate that passed
validation; its key is folded from the validation key, so that the run's four keys,
and every run made before it existed, stay as they were)."""


def run_starts(
    world: World, cfg: Config, keys: Keys | int, which: str, generation: int | jax.Array = 0
) -> Start:
    """One of a run's start sets (``START_SETS``), from the run's keys (or its seed).

    generation: whose training starts ("training" only).  Returns a ``Start``
    with a leading axis of the set's size.
    """
    keys = run_keys(keys) if isinstance(keys, int) else keys
    if which == "training":
        _, k_starts, _ = generation_keys(keys, generation)
        return sample_starts(world, cfg, k_starts, cfg.rollout.n_starts)
    if which == "heldout":
        return sample_starts(world, cfg, keys.heldout, cfg.success.heldout_starts)
    if which == "validation":
        return sample_starts(world, cfg, keys.validation, cfg.ga.champion_starts)
    if which == "confirmation":
        return sample_starts(world, cfg, jax.random.fold_in(keys.validation, 1), cfg.ga.confirm_starts)
    if which == "robust":  # the larger held-out set: a key of its own, beside the held-out one
        return sample_starts(world, cfg, jax.random.fold_in(keys.heldout, 1), cfg.success.robust_starts)
    raise ValueError(f"start set {which!r}: choose one of {', '.join(START_SETS)}")


class Trajectory(NamedTuple):
    """Per-step records, each with a leading time axis T.

    pos (T, 3) torso position (m); heading (T, 3) torso x axis; up_z (T,);
    qpos_joints (T, 12) joint angles (rad, actuator order); ctrl (T, 12)
    targets (rad); cpg_y (T, 8, 2) CPG outputs; feed, b (T, 8); reward (T,);
    active (T,) the episode is still running; foot_pos (T, 4, 3);
    contact_floor, contact_step (T, 4) feet touching the floor / the step;
    qpos (T, nq) the full MuJoCo state's positions (free joint then joints: what
    ``quadstep.viz.video`` renders).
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


def aggregate(cfg: Config, per_start: Any) -> jax.Array:
    """Combine (P, K) start fitnesses into (P,) per the config."""
    a = cfg.rollout.aggregate
    if a == "mean":
        return per_start.mean(axis=1)
    if a == "min":
        return per_start.min(axis=1)
    return jnp.percentile(per_start, float(a[1:]), axis=1)
