"""Terrain: the paper's step, stairs, or a slope before the step; fixed or drawn per episode.

Every kind is a row of boxes across the path, the last of them the top (the geom named
``step``, ``world.step_depth`` deep), with the goal on it:

    "step"    the paper's: one box ``world.step_height_ratio`` x leg B high, its face at
              ``world.step_x``.
    "stairs"  ``world.stairs`` steps, each rising ``world.step_height_ratio`` x leg B and
              (but the top) ``world.stair_run`` deep, the first face at ``world.step_x``.
    "slope"   a ramp of ``world.slope_deg`` over the ``world.slope_length`` m of ground
              before ``world.step_x``, then the step, ``world.step_height_ratio`` x leg B
              above the ramp's top.

``layout`` gives the boxes and the sites of one terrain, or of a batch of them, from two
numbers: the height ratio (each stair's rise) and the first face's x.  ``world.load``
builds the compiled world from it; ``model_fields`` (native MuJoCo, a batch's
per-simulation fields) and ``apply`` (one MJX episode) put a drawn terrain into the same
compiled model as new values of its fields, so that a generation's episodes can each
climb their own terrain with the shapes, and the compiled code, of one.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import constants as C

if TYPE_CHECKING:
    from quadstep.model.world import World, WorldConfig

KINDS = ("step", "stairs", "slope")
"""Values of ``world.terrain``."""

RAMP_THICKNESS = 0.05
"""Thickness of the slope's box (m): only its top surface is walked on."""

RAMP_OVERLAP = 0.01
"""How far the ramp's top runs on into the step's face (m), so no gap opens at the join."""


def geom_names(cfg: WorldConfig) -> tuple[str, ...]:
    """The terrain's box geoms, in the order of ``layout``'s rows; the last is the top."""
    if cfg.terrain == "stairs":
        return (*(C.STAIR_GEOM.format(j) for j in range(1, cfg.stairs)), C.STEP_GEOM)
    if cfg.terrain == "slope":
        return (C.RAMP_GEOM, C.STEP_GEOM)
    return (C.STEP_GEOM,)


class Layout(NamedTuple):
    """One terrain's boxes and sites (each with the leading axes of the inputs).

    size (..., n, 3): the boxes' half-sizes (m).  pos (..., n, 3): their centres (m).
    edge (..., 3): the first face's foot, the ``step_edge`` site (m).  goal (..., 3): the
    goal on the top (m).  top (...): the top's height above the floor (m).
    """

    size: Any
    pos: Any
    edge: Any
    goal: Any
    top: Any


def ramp_rise(cfg: WorldConfig) -> float:
    """Height of the slope's top end above the floor (m); 0 for the other kinds."""
    return cfg.slope_length * math.tan(math.radians(cfg.slope_deg)) if cfg.terrain == "slope" else 0.0


def ramp_quat(cfg: WorldConfig) -> np.ndarray:
    """The ramp's orientation (4,): its x axis pitched up by ``slope_deg`` about -y."""
    a = math.radians(cfg.slope_deg)
    return np.array([math.cos(a / 2), 0.0, -math.sin(a / 2), 0.0])


def layout(cfg: WorldConfig, leg_b: float, ratio: Any, face_x: Any, xp: Any = np) -> Layout:
    """The boxes and sites of the terrain of kind ``cfg.terrain``.

    Args:
      cfg: the world config (the kind and its fixed sizes).
      leg_b: leg B's length (m), from the compiled model.
      ratio: the height ratio (...,): the step's height, or each stair's rise, over leg B.
      face_x: the first face's x (...,) (m).
      xp: ``numpy`` (float64: what the compiler and native MuJoCo read) or ``jax.numpy``.

    Returns:
      ``Layout``.  The step kind computes its box exactly as the world always has (the
      paper's world stays bit-identical).
    """
    ratio, face_x = xp.asarray(ratio), xp.asarray(face_x)
    zero, one = xp.zeros_like(face_x), xp.ones_like(face_x)
    height = ratio * leg_b
    w2 = cfg.step_width / 2

    def box(x0, depth, z_top):
        size = xp.stack([depth / 2 * one, w2 * one, z_top / 2], axis=-1)
        pos = xp.stack([x0 + depth / 2, zero, z_top / 2], axis=-1)
        return size, pos

    boxes = []
    if cfg.terrain == "stairs":
        for j in range(cfg.stairs - 1):
            boxes.append(box(face_x + j * cfg.stair_run, cfg.stair_run * one, (j + 1) * height))
        top_x, top = face_x + (cfg.stairs - 1) * cfg.stair_run, cfg.stairs * height
    elif cfg.terrain == "slope":
        a, rise = math.radians(cfg.slope_deg), ramp_rise(cfg)
        half = (cfg.slope_length / math.cos(a) + RAMP_OVERLAP) / 2
        # the top surface's centre, then half the thickness down its normal (-sin a, 0, cos a)
        cx = face_x - cfg.slope_length / 2 + RAMP_OVERLAP * math.cos(a) / 2
        cz = rise / 2 + RAMP_OVERLAP * math.sin(a) / 2
        t2 = RAMP_THICKNESS / 2
        size = xp.stack([half * one, w2 * one, t2 * one], axis=-1)
        pos = xp.stack([cx + t2 * math.sin(a), zero, (cz - t2 * math.cos(a)) * one], axis=-1)
        boxes.append((size, pos))
        top_x, top = face_x, rise + height
    else:
        top_x, top = face_x, height
    boxes.append(box(top_x, cfg.step_depth * one, top))
    size = xp.stack([b[0] for b in boxes], axis=-2)
    pos = xp.stack([b[1] for b in boxes], axis=-2)
    edge = xp.stack([face_x, zero, zero], axis=-1)
    goal = xp.stack([cfg.goal_x * one, cfg.goal_y * one, top], axis=-1)
    return Layout(size=size, pos=pos, edge=edge, goal=goal, top=top)


def box_bounds(size: Any, xp: Any = np) -> tuple[Any, Any]:
    """A box's bounding volumes as the compiler sets them: aabb (..., 6) (centre offset 0,
    then the half-sizes) and rbound (...,), the radius of its bounding sphere."""
    aabb = xp.concatenate([xp.zeros_like(size), size], axis=-1)
    rbound = xp.sqrt((size * size).sum(axis=-1))
    return aabb, rbound


class TerrainParams(NamedTuple):
    """What varies from one episode's terrain to another's, (...) each.

    ratio: the height ratio (the step's height, or each stair's rise, over leg B).
    face_x: the first face's x (m).
    """

    ratio: Any
    face_x: Any


def alone(cfg: WorldConfig, params: TerrainParams) -> WorldConfig:
    """The world config whose own terrain is ``params`` (scalars): what ``world.load``
    compiles for one drawn terrain (to film it, or to check an episode against)."""
    import dataclasses

    return dataclasses.replace(cfg, step_height_ratio=float(params.ratio), step_x=float(params.face_x))


def sample(key: jax.Array, world_cfg: WorldConfig, rcfg: Any, n: int) -> TerrainParams:
    """n terrains drawn from ``rollout.height_min .. height_max`` (ratio) and
    ``world.step_x +- rollout.step_x_noise`` (m), uniform; (n,) float32 each."""
    k_height, k_x = jax.random.split(key)
    ratio = jax.random.uniform(k_height, (n,), minval=rcfg.height_min, maxval=rcfg.height_max)
    dx = rcfg.step_x_noise * jax.random.uniform(k_x, (n,), minval=-1, maxval=1)
    return TerrainParams(ratio=ratio, face_x=world_cfg.step_x + dx)


def top(world: World, params: TerrainParams, xp: Any = np) -> Any:
    """The top's height (m) of each terrain of ``params``, (...)."""
    dtype = np.float64 if xp is np else None
    ratio = xp.asarray(params.ratio, dtype)
    return layout(world.cfg, world.leg_b_length, ratio, xp.zeros_like(ratio), xp).top


def ground_height(world: World, params: TerrainParams | None, x: Any, y: Any, xp: Any = np) -> Any:
    """Height (m) of the terrain's surface at points (x, y) (..., m) (m): the floor, a
    stair, the ramp or the top, of each episode's terrain (params (...,)) or the world's
    (None).  What a rangefinder pointing down at (x, y) would report, less its height."""
    cfg, leg_b = world.cfg, world.leg_b_length
    if params is None:
        ratio, face = cfg.step_height_ratio, cfg.step_x
    else:
        ratio, face = xp.asarray(params.ratio)[..., None], xp.asarray(params.face_x)[..., None]
    h = ratio * leg_b
    if cfg.terrain == "stairs":
        end = face + (cfg.stairs - 1) * cfg.stair_run + cfg.step_depth
        z = sum(xp.where(x >= face + j * cfg.stair_run, h, 0.0) for j in range(cfg.stairs))
    else:
        end = face + cfg.step_depth
        z = xp.where(x >= face, h + ramp_rise(cfg), 0.0)
        if cfg.terrain == "slope":
            start, tan = face - cfg.slope_length, math.tan(math.radians(cfg.slope_deg))
            z = xp.where((x >= start) & (x < face), (x - start) * tan, z)
    on = (x < end) & (xp.abs(y) < cfg.step_width / 2)
    return xp.where(on, z, 0.0)


FIELDS = ("geom_size", "geom_pos", "geom_aabb", "geom_rbound", "site_pos")
"""The model fields a terrain sets (what differs between two compiled terrains of a kind)."""


def model_fields(world: World, params: TerrainParams, xp: Any = np) -> dict[str, Any]:
    """The model's ``FIELDS`` for each terrain of ``params`` (leading axes (...)), every
    other row as compiled.

    With ``xp=numpy`` the values are float64, computed as ``world.load`` computes a
    compiled terrain's (native MuJoCo's per-simulation fields, ``Batch.expand``: the same
    episode as that terrain's own compiled model); with ``xp=jax.numpy`` they are MJX's
    float32 (one episode's, ``apply``).
    """
    m = world.model
    dtype = np.float64 if xp is np else None
    ratio, face_x = xp.asarray(params.ratio, dtype), xp.asarray(params.face_x, dtype)
    lay = layout(world.cfg, world.leg_b_length, ratio, face_x, xp)
    aabb, rbound = box_bounds(lay.size, xp)
    lead = xp.shape(lay.top)

    def put(field: str, ids: np.ndarray, rows: Any) -> Any:
        compiled = getattr(m, field)
        base = xp.broadcast_to(xp.asarray(compiled, rows.dtype), lead + compiled.shape)
        at = (Ellipsis, ids) + (slice(None),) * (compiled.ndim - 1)
        if xp is np:
            out = base.copy()
            out[at] = rows
            return out
        return base.at[at].set(rows)

    geoms, sites = world.terrain_geoms, world.terrain_sites
    return {
        "geom_size": put("geom_size", geoms, lay.size),
        "geom_pos": put("geom_pos", geoms, lay.pos),
        "geom_aabb": put("geom_aabb", geoms, aabb),
        "geom_rbound": put("geom_rbound", geoms, rbound),
        "site_pos": put("site_pos", sites, xp.stack([lay.edge, lay.goal], axis=-2)),
    }


def apply(mx: Any, world: World, params: TerrainParams) -> Any:
    """The MJX model with one episode's terrain (params scalars; vmap it for a batch)."""
    fields = model_fields(world, params, jnp)
    return mx.replace(**{k: v.astype(getattr(mx, k).dtype) for k, v in fields.items()})
