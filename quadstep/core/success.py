"""When a controller has done what the paper asks, judged from trajectories.

An episode succeeds when the torso has crossed the step (every foot has been
beyond the step's front face, so on top of the platform), has come within the
goal radius (``world.goal_radius``, 0.25 m: about one body length, the torso's
centre within a body's reach of the goal), and had not
fallen or gone unstable before it got there.  A controller succeeds when at
least ``rate`` of ``heldout_starts`` randomised starts, drawn from a key that
training never uses, are successful episodes: a gait that works from one start
only is luck, not a gait.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadstep import constants as C


@dataclass(frozen=True)
class SuccessConfig:
    """Attributes:
    heldout_starts: starts the held-out judgement uses.
    rate: fraction of them that must succeed.
    """

    heldout_starts: int = 32
    rate: float = 0.8


def episode_success(summary) -> np.ndarray:
    """Per-episode success from Summary fields (any leading shape)."""
    return (
        np.asarray(summary.reached)
        & np.asarray(summary.crossed)
        & ~np.asarray(summary.fallen)
        & ~np.asarray(summary.unstable)
    )


def success_from_trajectory(
    pos: np.ndarray,
    up_z: np.ndarray,
    foot_x: np.ndarray,
    *,
    goal_xy: np.ndarray,
    goal_radius: float,
    step_x: float,
    foot_radius: float,
    min_up_z: float,
) -> bool:
    """The same criterion from raw per-step arrays (for recorded or constructed paths).

    Args:
      pos: torso positions (T, 3) (m).
      up_z: z of the torso's up axis (T,).
      foot_x: feet x positions (T, 4) (m).
      goal_xy: (2,) goal; goal_radius, step_x, foot_radius (m).
      min_up_z: cos of the tilt limit.
    Only the steps up to the first arrival at the goal count: after it the
    episode is over.
    """
    dist = np.linalg.norm(pos[:, :2] - goal_xy, axis=1)
    at_goal = np.nonzero(dist < goal_radius)[0]
    if len(at_goal) == 0:
        return False
    t = at_goal[0]
    upright = bool(np.all(up_z[: t + 1] >= min_up_z))
    crossed = bool(np.all(np.any(foot_x[: t + 1] > step_x + foot_radius, axis=0)))
    return upright and crossed


def climb_order(contact_step: np.ndarray) -> tuple[str, ...]:
    """Legs in the order they first touched the step, from (T, 4) foot contacts.

    Legs that never touched it are left out.  Ties (the same step) keep the
    leg order FL, FR, HL, HR.
    """
    contact_step = np.asarray(contact_step, bool)
    if contact_step.ndim != 2 or contact_step.shape[1] != 4:
        raise ValueError(
            f"contact_step must be (T, 4) booleans, one column per foot; got {contact_step.shape}"
        )
    first = np.where(contact_step.any(axis=0), np.argmax(contact_step, axis=0), -1)
    return order_from_first_steps(first)


def order_from_first_steps(first_step: np.ndarray) -> tuple[str, ...]:
    """Legs in the order of their first step index (4,) (-1: never, left out).

    ``Summary.foot_on_step`` (the first step each foot stood on the step's top)
    gives the order the legs climbed the step; ties keep FL, FR, HL, HR.
    """
    first = [int(x) for x in np.asarray(first_step).reshape(-1)]
    if len(first) != 4:
        raise ValueError(f"first_step must hold one step index per foot (4,); got {len(first)}")
    legs = sorted((f for f in range(4) if first[f] >= 0), key=lambda f: (first[f], f))
    return tuple(C.LEGS[f] for f in legs)
