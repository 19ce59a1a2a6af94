"""Names shared by the MJCF, the controller and the analysis: one place for them."""

from __future__ import annotations

from pathlib import Path

LEGS = ("FL", "FR", "HL", "HR")
"""Leg order used everywhere (CPG index, ANN joint-1 inputs, actuator blocks)."""
FL, FR, HL, HR = range(4)
FRONT_LEGS = (FL, FR)
HIND_LEGS = (HL, HR)

JOINTS_PER_LEG = ("j1", "j2", "j3")
JOINT_NAMES = tuple(f"{leg}_{j}" for leg in LEGS for j in JOINTS_PER_LEG)
"""Joint and actuator names, leg-major: FL_j1, FL_j2, FL_j3, FR_j1, ..."""
J1_NAMES = tuple(f"{leg}_j1" for leg in LEGS)
J2_NAMES = tuple(f"{leg}_j2" for leg in LEGS)
FOOT_GEOMS = tuple(f"{leg}_foot" for leg in LEGS)
FOOT_SITES = FOOT_GEOMS

PAPER_CLIMB_ORDER = ("FR", "FL", "HR", "HL")
"""The order the paper's creature put its legs onto the step: right-front, left-front,
right-hind, left-hind."""

CRAWL_ORDER = (HL, FL, HR, FR)
"""Swing order of the crawl (lateral-sequence walk): each leg a quarter cycle
after the previous one, the gait of most walking quadrupeds."""

TORSO_BODY = "torso"
GOAL_SITE = "goal"
STEP_GEOM = "step"
STEP_EDGE_SITE = "step_edge"
STAIR_GEOM = "stair{}"
"""Stairs below the top (``world.terrain="stairs"``): stair1, stair2, ...; the top is STEP_GEOM."""
RAMP_GEOM = "ramp"
"""The slope before the step (``world.terrain="slope"``)."""
FLOOR_GEOM = "floor"

SENSOR_GOAL = "goal_in_torso"
SENSOR_STEP = "torso_from_step"
SENSOR_UP = "torso_up"
SENSOR_POS = "torso_pos"
SENSOR_HEADING = "torso_heading"


def _assets_dir() -> Path:
    # an installed wheel carries the assets inside the package; a checkout has them at its root
    here = Path(__file__).resolve().parent
    for cand in (here / "assets" / "mjcf", here.parent / "assets" / "mjcf"):
        if cand.is_dir():
            return cand
    return here.parent / "assets" / "mjcf"


ASSETS_DIR = _assets_dir()
SCENE_XML = ASSETS_DIR / "scene.xml"

SEED_MAX = 2**32 - 1
"""The largest seed: ``jax.random.key`` keeps a seed's low 32 bits (without jax's x64
mode), so seed 2**32 would be seed 0 again and -1 would be 2**32 - 1, and it raises
OverflowError beyond 64 bits."""

ENGINES = ("mjx", "native")
"""The engines that run episodes (``quadstep.engines``); ``rollout.engine`` also takes "auto"."""
EPISODE_STARTS = ("heldout", "training")
"""The start sets one recorded episode (``quadstep.Episode``) is drawn from."""
