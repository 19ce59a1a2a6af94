"""The MuJoCo world: the quadruped, the terrain and the goal, compiled from MJCF.

``load(cfg)`` reads ``assets/mjcf/scene.xml`` (or ``cfg.mjcf``), builds the terrain
(``cfg.terrain``: the paper's step by default, or stairs, or a slope before the step;
``quadstep.model.terrain``), places the goal on its top, and compiles it.  The step's
height is ``cfg.step_height_ratio`` times leg B's length, where the length is measured in
the compiled model (joint 3's anchor to the foot centre), so the paper's "one
quarter of leg B" holds whatever leg the MJCF describes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from quadstep import constants as C
from quadstep.errors import WorldError
from quadstep.model import terrain as terrain_mod


@dataclass(frozen=True)
class WorldConfig:
    """Where things are and how the physics is stepped (the paper leaves all open).

    Attributes:
      mjcf: scene file; empty for the packaged ``assets/mjcf/scene.xml``.
      step_height_ratio: step height / leg B length (the paper: 1/4); with stairs, each
        stair's rise; with a slope, the step's height above the ramp's top.
      step_x: x of the step's front face (m), the first stair's with stairs; the creature
        starts at x = 0.
      step_depth, step_width: extent of the step platform (the top) along x and y (m).
      goal_x, goal_y: the goal, on the top (m).
      goal_radius: the torso within this horizontal distance of the goal has
        reached it (m): the torso centre within 0.25 m puts its head over the goal
        (the torso is 0.4 m long).
      timestep: physics step (s); the controller runs every step.
      iterations, ls_iterations: constraint solver iterations (MJX speed; see
        docs/performance.md for what lower values cost).
      solver: the constraint solver, "newton" (MuJoCo's default) or "cg"
        (conjugate gradient: no Hessian to factor, cheaper per iteration in MJX).
      max_contacts: MJX keeps only this many contact slots, the deepest ones
        (its ``max_contact_points``; 0: one per contact pair).  The four feet
        touch at most four surfaces at once except on the step's edge, so 4 drops
        nothing in a walk.  Native MuJoCo ignores it (it only ever builds the
        contacts that touch).
      joint_limits: keep the joint range constraints (the servo targets are
        already clipped to the ranges, so they bind only under large loads).
      terrain: "step" (the paper's), "stairs" or "slope" (``terrain.KINDS``; see
        ``quadstep.model.terrain``).
      stairs: with "stairs", how many (the last is the top).
      stair_run: with "stairs", each stair's depth but the top's (m).
      slope_deg, slope_length: with "slope", the ramp's angle (deg) and the length of
        ground it covers before the step (m).
      servo_force: every servo's torque limit (+-N m); 0 keeps the MJCF's (+-5 N m): a
        what-if of stronger or weaker motors (the terrain study's torque case).
    """

    mjcf: str = ""
    step_height_ratio: float = 0.25
    step_x: float = 0.6
    step_depth: float = 3.0
    step_width: float = 3.0
    goal_x: float = 1.2
    goal_y: float = 0.0
    goal_radius: float = 0.25
    timestep: float = 0.01
    iterations: int = 1
    ls_iterations: int = 4
    solver: str = "newton"
    max_contacts: int = 0
    joint_limits: bool = True
    terrain: str = "step"
    stairs: int = 3
    stair_run: float = 0.3
    slope_deg: float = 10.0
    slope_length: float = 0.5
    servo_force: float = 0.0


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class World:
    """A compiled world and what the controller and analysis need to read it.

    Attributes:
      cfg: the config it was built from.
      model: the compiled MuJoCo model.
      leg_b_length: joint 3 to foot centre (m).
      step_height: the top (the step's, the last stair's) above the floor (m).
      start_pos: torso start position (3,) (m).
      sensor: name -> slice into sensordata.
    """

    cfg: WorldConfig
    model: mujoco.MjModel
    leg_b_length: float
    step_height: float
    start_pos: np.ndarray
    sensor: dict[str, slice] = field(default_factory=dict)

    @property
    def goal(self) -> np.ndarray:
        return np.array([self.cfg.goal_x, self.cfg.goal_y, self.step_height])

    @property
    def start_distance(self) -> float:
        return float(np.linalg.norm(self.goal[:2] - self.start_pos[:2]))

    def ids(self, objtype: mujoco.mjtObj, names: Sequence[str]) -> np.ndarray:
        """MuJoCo ids (n,) of the named objects of a type (-1 where a name is unknown)."""
        return np.array([mujoco.mj_name2id(self.model, objtype, n) for n in names])

    @functools.cached_property
    def j1_limit(self) -> np.ndarray:
        """Upper range limit of each leg's joint 1 (rad), (4,), read-only."""
        jid = self.ids(mujoco.mjtObj.mjOBJ_JOINT, C.J1_NAMES)
        return _read_only(self.model.jnt_range[jid, 1].copy())

    @functools.cached_property
    def j1_sensors(self) -> np.ndarray:
        """Indices (4,) into sensordata of each leg's joint-1 angle, read-only."""
        return _read_only(
            np.concatenate([np.arange(self.sensor[n].start, self.sensor[n].stop) for n in C.J1_NAMES])
        )

    @functools.cached_property
    def terrain_geoms(self) -> np.ndarray:
        """Geom ids (n,) of the terrain's boxes, in ``terrain.layout``'s order (the top last)."""
        return _read_only(self.ids(mujoco.mjtObj.mjOBJ_GEOM, terrain_mod.geom_names(self.cfg)))

    @functools.cached_property
    def terrain_sites(self) -> np.ndarray:
        """Site ids (2,) of the first face's foot and the goal, the sites a terrain moves."""
        return _read_only(self.ids(mujoco.mjtObj.mjOBJ_SITE, (C.STEP_EDGE_SITE, C.GOAL_SITE)))

    @property
    def foot_geoms(self) -> np.ndarray:
        """Geom ids of the feet (4,), in leg order FL, FR, HL, HR."""
        return self.ids(mujoco.mjtObj.mjOBJ_GEOM, C.FOOT_GEOMS)


def mjcf_path(cfg: WorldConfig) -> Path:
    return Path(cfg.mjcf) if cfg.mjcf else C.SCENE_XML


def _spec(path: Path) -> mujoco.MjSpec:
    if not path.is_file():
        raise WorldError(
            f"MJCF file {path} does not exist; set world.mjcf to a scene file or "
            "leave it empty for the packaged assets/mjcf/scene.xml."
        )
    try:
        return mujoco.MjSpec.from_file(os.fspath(path))
    except Exception as e:  # MuJoCo raises ValueError with file and line
        raise WorldError(f"MJCF file {path} does not parse: {e}") from None


def _leg_b_length(model: mujoco.MjModel) -> float:
    """Distance from FL's joint 3 anchor to its foot site, in leg B's frame."""
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "FL_j3")
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "FL_foot")
    if jid < 0 or sid < 0:
        raise WorldError("the MJCF has no joint FL_j3 or site FL_foot (see constants.py)")
    if model.site_bodyid[sid] != model.jnt_bodyid[jid]:
        raise WorldError("site FL_foot must be on the body that joint FL_j3 moves (leg B)")
    return float(np.linalg.norm(model.site_pos[sid] - model.jnt_pos[jid]))


MAX_EXTENT = 1000.0
"""The largest length of the world (m): the step's place and size, the goal's place and
radius.  MJX computes in float32 (about 7 digits), so a longer world would lose the
fraction of a millimetre that a foot's contact with the step's edge needs."""

REACH_RATIO = 0.9
"""A step (or stair) higher than this x leg B is above the hips: a world may have one, but
the legs cannot reach its top (``load`` warns)."""

MAX_SLOPE_DEG = 45.0
"""The steepest slope (deg): beyond it a foot slides on the friction of any floor."""

MIN_SIZE = 1e-3
"""The smallest height, width and depth of the step (m): below a millimetre it is no step
(and MuJoCo refuses a size that rounds to 0)."""

_INT_MAX = 2**31 - 1  # MuJoCo's options are C ints


def check(cfg: WorldConfig) -> None:
    """Raise WorldError for a config no world can be built from."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise WorldError(f"world.{f.name}={value} must be a finite number (not NaN or infinity)")
        if isinstance(value, int) and not isinstance(value, bool) and not -_INT_MAX - 1 <= value <= _INT_MAX:
            raise WorldError(f"world.{f.name}={value} is out of range (must be within +-{_INT_MAX})")
    if not cfg.step_height_ratio > 0:
        raise WorldError(
            f"world.step_height_ratio={cfg.step_height_ratio} must be > 0 "
            "(the step's height as a fraction of leg B; the paper uses 0.25)."
        )
    if not cfg.servo_force >= 0:
        raise WorldError(
            f"world.servo_force={cfg.servo_force}: give a torque limit in N m, or 0 for the MJCF's"
        )
    if cfg.terrain not in terrain_mod.KINDS:
        raise WorldError(f"world.terrain={cfg.terrain!r}: choose one of {', '.join(terrain_mod.KINDS)}")
    if cfg.terrain == "stairs" and not (cfg.stairs >= 1 and cfg.stair_run >= MIN_SIZE):
        raise WorldError(
            f"world.stairs={cfg.stairs}, world.stair_run={cfg.stair_run}: stairs need at least one "
            f"stair and a run of at least {MIN_SIZE:g} m"
        )
    if cfg.terrain == "slope" and not (0 < cfg.slope_deg <= MAX_SLOPE_DEG and cfg.slope_length >= MIN_SIZE):
        raise WorldError(
            f"world.slope_deg={cfg.slope_deg}, world.slope_length={cfg.slope_length}: a slope rises "
            f"by more than 0 and at most {MAX_SLOPE_DEG:g} deg, over at least {MIN_SIZE:g} m"
        )
    start = cfg.step_x - (cfg.slope_length if cfg.terrain == "slope" else 0.0)
    if not start > 0.3:
        what = (
            "world.step_x - world.slope_length (where the slope begins)"
            if cfg.terrain == "slope"
            else "world.step_x"
        )
        raise WorldError(f"{what} = {start:g} m must be > 0.3 m (in front of the torso)")
    top_x = cfg.step_x + (cfg.stairs - 1) * cfg.stair_run if cfg.terrain == "stairs" else cfg.step_x
    if not cfg.goal_x > top_x:
        where = (
            f"the top stair's face (x = {top_x:g} m)"
            if cfg.terrain == "stairs"
            else f"the step (step_x={cfg.step_x})"
        )
        raise WorldError(f"world.goal_x={cfg.goal_x} must lie beyond {where}: the goal is on the top")
    if cfg.goal_x >= top_x + cfg.step_depth:
        raise WorldError("world.goal_x must lie on the top: < its face's x + world.step_depth")
    for name in ("step_depth", "step_width"):
        if not getattr(cfg, name) >= MIN_SIZE:
            raise WorldError(f"world.{name}={getattr(cfg, name)} must be >= {MIN_SIZE:g} m (the step's size)")
    if not abs(cfg.goal_y) < cfg.step_width / 2:
        raise WorldError(
            f"world.goal_y={cfg.goal_y} must lie on the step: |goal_y| < step_width / 2 = {cfg.step_width / 2:g}"
        )
    for name in (
        "step_x",
        "step_depth",
        "step_width",
        "goal_x",
        "goal_y",
        "goal_radius",
        "stair_run",
        "slope_length",
    ):
        if abs(getattr(cfg, name)) > MAX_EXTENT:
            raise WorldError(
                f"world.{name}={getattr(cfg, name)} is too far: world lengths must be within "
                f"{MAX_EXTENT:g} m (MJX computes in float32)"
            )
    if not (cfg.timestep > 0 and cfg.goal_radius > 0):
        raise WorldError("world.timestep and world.goal_radius must be > 0")
    if cfg.iterations < 1 or cfg.ls_iterations < 1:
        raise WorldError("world.iterations and world.ls_iterations must be >= 1")
    if cfg.solver not in ("newton", "cg"):
        raise WorldError(f"world.solver={cfg.solver!r}: choose 'newton' or 'cg'")
    if cfg.max_contacts < 0:
        raise WorldError(f"world.max_contacts={cfg.max_contacts} must be >= 0 (0: one per contact pair)")


def _build_terrain(spec: mujoco.MjSpec, cfg: WorldConfig, leg_b: float) -> float:
    """Size and place the terrain's boxes (adding the stairs or the ramp, with their contact
    pairs with the feet) and the step-edge and goal sites, from ``terrain.layout``; return
    the top's height (m)."""
    step = spec.geom(C.STEP_GEOM)
    if step is None:
        raise WorldError(f"the MJCF has no geom named {C.STEP_GEOM!r}")
    for name in (C.STEP_EDGE_SITE, C.GOAL_SITE):
        if spec.site(name) is None:
            raise WorldError(f"the MJCF has no site named {name!r} (see constants.py)")
    lay = terrain_mod.layout(cfg, leg_b, cfg.step_height_ratio, cfg.step_x)
    names = terrain_mod.geom_names(cfg)
    for name in names[:-1]:  # stairs or the ramp, before the top, built like the step
        if spec.geom(name) is not None:
            raise WorldError(f"the MJCF already has a geom named {name!r}, which world.terrain builds")
        g = spec.worldbody.add_geom(
            name=name, type=mujoco.mjtGeom.mjGEOM_BOX, contype=0, conaffinity=0, material=step.material
        )
        if name == C.RAMP_GEOM:
            g.quat = terrain_mod.ramp_quat(cfg)
        for foot in C.FOOT_GEOMS:
            spec.add_pair(geomname1=foot, geomname2=name)
    for name, size, pos in zip(names, lay.size, lay.pos, strict=True):
        spec.geom(name).size = size.tolist()
        spec.geom(name).pos = pos.tolist()
    spec.site(C.STEP_EDGE_SITE).pos = lay.edge.tolist()
    spec.site(C.GOAL_SITE).pos = lay.goal.tolist()
    spec.site(C.GOAL_SITE).size = [cfg.goal_radius, 0.002, 0.0]
    return float(lay.top)


def load(cfg: WorldConfig | None = None, *, nuserdata: int = 0) -> World:
    """Build the world: parse the MJCF, build the terrain, place the goal on its top, compile.

    nuserdata: slots of ``mjData.userdata`` to add (no MuJoCo computation reads them:
    the same physics; the native engine keeps each episode's address there)."""
    cfg = cfg or WorldConfig()
    check(cfg)
    spec = _spec(mjcf_path(cfg))
    try:
        base = spec.compile()
    except MemoryError:
        raise
    except Exception as e:
        raise WorldError(f"MJCF file {mjcf_path(cfg)} does not compile: {e}") from None
    leg_b = _leg_b_length(base)
    height = cfg.step_height_ratio * leg_b
    if not height >= MIN_SIZE:
        raise WorldError(
            f"world.step_height_ratio={cfg.step_height_ratio} makes a step {height:.3g} m high "
            f"(leg B is {leg_b:.3g} m): it must be >= {MIN_SIZE:g} m"
        )

    if cfg.step_height_ratio > REACH_RATIO:
        warnings.warn(
            f"world.step_height_ratio={cfg.step_height_ratio}: a step (or stair) higher than "
            f"{REACH_RATIO:g} x leg B is above the hips; the legs cannot reach its top",
            stacklevel=2,
        )
    top = _build_terrain(spec, cfg, leg_b)
    spec.option.timestep = cfg.timestep
    spec.option.iterations = cfg.iterations
    spec.option.ls_iterations = cfg.ls_iterations
    solvers = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
    spec.option.solver = solvers[cfg.solver]
    if nuserdata:
        spec.nuserdata = nuserdata
    if cfg.max_contacts:
        spec.add_numeric(name="max_contact_points", data=[float(cfg.max_contacts)])
    if cfg.servo_force:
        for a in spec.actuators:
            a.forcerange = [-cfg.servo_force, cfg.servo_force]
    if not cfg.joint_limits:
        for j in spec.joints:
            if j.type == mujoco.mjtJoint.mjJNT_HINGE:
                j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    try:
        model = spec.compile()
    except MemoryError:
        raise
    except Exception as e:  # MuJoCo's ValueError, e.g. a size it cannot use
        raise WorldError(
            f"MJCF file {mjcf_path(cfg)} does not compile with this world config "
            f"(world.step_*, world.goal_*): {e}"
        ) from None

    sensor = {}
    for i in range(model.nsensor):
        adr, dim = model.sensor_adr[i], model.sensor_dim[i]
        sensor[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i)] = slice(adr, adr + dim)
    for name in (C.SENSOR_GOAL, C.SENSOR_STEP, C.SENSOR_UP, C.SENSOR_POS, C.SENSOR_HEADING):
        if name not in sensor:
            raise WorldError(f"the MJCF has no sensor named {name!r} (see constants.py)")
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, C.TORSO_BODY)
    return World(
        cfg=cfg,
        model=model,
        leg_b_length=leg_b,
        step_height=top,
        start_pos=model.body_pos[torso].copy(),
        sensor=sensor,
    )
