"""When a controller has done what the paper asks, judged from episode summaries.

An episode succeeds when the torso has crossed the step (every foot has been
beyond the step's front face, so on top of the platform), has come within the
goal radius (``world.goal_radius``, 0.25 m: about one body length, the torso's
centre within a body's reach of the goal), and had not
fallen or gone unstable before it got there.  The episode rules that set those
``rules.Summary`` fields (and freeze them at the arrival) are ``rules.Rules``, the same
in both engines.  A controller succeeds when at
least ``rate`` of ``heldout_starts`` randomised starts, drawn from a key that
training never uses, are successful episodes: a gait that works from one start
only is luck, not a gait.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from quadstep import constants as C


@dataclass(frozen=True)
class SuccessConfig:
    """Attributes:
    heldout_starts: starts the held-out judgement uses.
    rate: fraction of them that must succeed.
    robust_starts: starts of the larger held-out set (a key of its own), on which every
      run's champion is judged in both engines as well (0: none).  Out of 32 starts a
      verdict moves by several when the gait is near the bar; out of 128, by about half as much.
    """

    heldout_starts: int = 32
    rate: float = 0.8
    robust_starts: int = 128


def episode_success(summary: Any) -> np.ndarray:
    """Per-episode success from Summary fields (any leading shape)."""
    return (
        np.asarray(summary.reached)
        & np.asarray(summary.crossed)
        & ~np.asarray(summary.fallen)
        & ~np.asarray(summary.unstable)
    )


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
