"""The paper's fitness, eq (9), with its pole handled and its episode rules named.

    E = sum_i r_i,     r_i = 1 / max(D_i / unit - cos A_i, min_denominator)        (9)

D_i: horizontal distance torso -> goal; A_i: angle between the torso's heading
and the direction to the goal.  Eq (9) has a pole where D - cos A = 0 (D <= 1
unit, facing the goal) and is negative past it; the clamp at ``min_denominator``
removes both, so 0 < r_i <= 1 / min_denominator and E is always finite.  With D
in units of 0.1 m and the clamp at 0.5, the cap is met exactly 0.15 m from the
goal facing it (D/unit - cos A = 1.5 - 1), inside the goal radius (0.25 m,
``world.goal_radius``), so the clamp changes nothing farther out; on the radius
eq (9) pays at most 1 / (2.5 - 1) = 2/3.

Two episode rules that the paper leaves open, as named terms:
  * ``fallen``: once the torso tilts past ``tilt_limit_deg`` the creature has
    flipped; every later step earns 0 (so a fall costs what is left of the episode).
  * ``at_goal``: "end" (default) ends the episode when the torso is within the
    goal radius; every remaining step earns the cap (credited at the arrival), so
    reaching the goal sooner is worth more, and nothing after it (walking on, tipping
    over, the physics blowing up) can spoil or improve it: ``rules.Rules`` freezes the
    episode's outcome at the arrival.  "continue" keeps eq (9) and the fall and
    unstable rules running, so the creature must stay at the goal (and upright).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class FitnessConfig:
    """Attributes:
    distance_unit: the unit of D in eq (9) (m).
    min_denominator: the clamp on D/unit - cos A; the per-step reward's cap is its inverse.
    tilt_limit_deg: torso tilt (from vertical) beyond which the creature has fallen.
    at_goal: "end" or "continue" (see the module docstring).
    """

    distance_unit: float = 0.1
    min_denominator: float = 0.5
    tilt_limit_deg: float = 60.0
    at_goal: str = "end"

    def check(self) -> None:
        for name in ("distance_unit", "min_denominator", "tilt_limit_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"fitness.{name}={getattr(self, name)} must be a finite number")
        if not self.distance_unit > 0:
            raise ValueError(f"fitness.distance_unit={self.distance_unit} must be > 0 (metres)")
        if not self.min_denominator > 0:
            raise ValueError(
                f"fitness.min_denominator={self.min_denominator} must be > 0: it keeps "
                "eq (9) away from its pole at D - cos A = 0"
            )
        if not 0 < self.tilt_limit_deg <= 180:
            raise ValueError(f"fitness.tilt_limit_deg={self.tilt_limit_deg} must be in (0, 180]")
        if self.at_goal not in ("end", "continue"):
            raise ValueError(f"fitness.at_goal={self.at_goal!r}: choose 'end' or 'continue'")

    @property
    def cap(self) -> float:
        """Largest reward one step can earn."""
        return 1.0 / self.min_denominator

    @property
    def min_up_z(self) -> float:
        """cos(tilt limit): the smallest z of the torso's up axis still upright."""
        return math.cos(math.radians(self.tilt_limit_deg))


def step_reward(cfg: FitnessConfig, distance: jax.Array, cos_angle: jax.Array) -> jax.Array:
    """Eq (9)'s summand: 1 / max(D/unit - cos A, min_denominator).

    Args:
      distance: D, horizontal torso-goal distance (m), any shape.
      cos_angle: cos A, same shape.
    """
    denom = distance / cfg.distance_unit - cos_angle
    return 1.0 / jnp.maximum(denom, cfg.min_denominator)


def heading_cos(heading_xy: jax.Array, to_goal_xy: jax.Array) -> jax.Array:
    """cos of the angle between two horizontal directions, (..., 2) -> (...).

    A zero vector (torso exactly on the goal, or heading straight up) gives 1:
    there is no direction to miss."""
    num = heading_xy[..., 0] * to_goal_xy[..., 0] + heading_xy[..., 1] * to_goal_xy[..., 1]
    den = jnp.hypot(heading_xy[..., 0], heading_xy[..., 1]) * jnp.hypot(
        to_goal_xy[..., 0], to_goal_xy[..., 1]
    )
    return jnp.where(den > 1e-9, num / jnp.where(den > 1e-9, den, 1.0), 1.0)
