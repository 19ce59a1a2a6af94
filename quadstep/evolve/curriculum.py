"""A terrain curriculum: the terrain rises a stage each time the population succeeds.

``curriculum.key`` names the terrain field that rises (one of ``KEYS``) and
``curriculum.stages`` the values it takes before the config's own, which is the last
stage: with ``key="world.step_height_ratio"``, ``stages="0.25,0.35,0.45"`` and
``world.step_height_ratio=0.5`` a run climbs 0.25, 0.35, 0.45 and then 0.5 x leg B.
Each stage runs until the stop at success's check passes on its terrain
(``quadstep.runs.until_success``; the curriculum needs ``ga.until_success``); the next
stage then begins from the same population, and the run stops when the last stage
succeeds.  ``ga.generations`` bounds all stages together.

Which stage a generation runs at is a function of the metrics rows before it
(``quadstep.runs.until_success.stage_at``): each row records its stage, and a row whose check passed moves the next
generation one stage up.  A resumed run reads its stage from its checkpoint's rows and
goes on bit for bit.  At a stage's first generation (``restart``) the best-so-far is
forgotten (a score on a lower terrain is no record on a higher one) and an averaging
GA's running means start again; the population, its ranking and the strategy's search
state go on.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import jax.numpy as jnp

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.evolve.generation import EvolveState

KEYS = (
    "world.step_height_ratio",
    "world.stairs",
    "world.stair_run",
    "world.slope_deg",
    "world.slope_length",
    "world.step_x",
    "rollout.height_min",
    "rollout.height_max",
)
"""The fields a curriculum can raise: the terrain's (``quadstep.model.terrain``) and the
drawn terrains' range (``rollout.random_terrain``)."""


@dataclass(frozen=True)
class CurriculumConfig:
    """Attributes:
    key: the config field that rises stage by stage (one of ``KEYS``); "" for none.
    stages: its values before the config's own (the last stage), comma-separated in
      the order they are trained, e.g. "0.25,0.35,0.45".
    """

    key: str = ""
    stages: str = ""

    def check(self, cfg: Config) -> None:
        """ValueError naming what to change unless the curriculum can make a run of cfg."""
        if not self.key and not self.stages:
            return
        if self.key not in KEYS:
            raise ValueError(
                f"curriculum.key={self.key!r}: a curriculum raises one of {', '.join(KEYS)}; "
                "or leave curriculum.key and curriculum.stages empty for none"
            )
        values(cfg)  # its own errors
        if not cfg.ga.until_success:
            raise ValueError(
                "a curriculum moves to its next stage when the stop at success's check passes: "
                "set ga.until_success=true, or leave curriculum.key and curriculum.stages empty"
            )


def enabled(cfg: Config) -> bool:
    """Whether cfg's run has a curriculum."""
    return bool(cfg.curriculum.key)


def values(cfg: Config) -> list[Any]:
    """Every stage's value of ``curriculum.key``, the config's own last (one stage: none)."""
    cur = cfg.curriculum
    if not cur.key:
        return []
    own = _get(cfg, cur.key)
    kind = type(own)
    texts = [t.strip() for t in cur.stages.split(",")] if cur.stages.strip() else []
    if not texts:
        raise ValueError(
            f"curriculum.key={cur.key!r} with no curriculum.stages: give the values before "
            f"{cur.key}={own!r}, comma-separated (e.g. curriculum.stages=0.25,0.35)"
        )
    out = []
    for t in texts:
        try:
            v = kind(t)
        except ValueError:
            raise ValueError(
                f"curriculum.stages={cur.stages!r}: {t!r} is not {'an integer' if kind is int else 'a number'} "
                f"as {cur.key} takes"
            ) from None
        if kind is float and not math.isfinite(v):
            raise ValueError(f"curriculum.stages={cur.stages!r}: {t!r} is not a finite number")
        out.append(v)
    if len(set(out + [own])) != len(out) + 1:
        raise ValueError(
            f"curriculum.stages={cur.stages!r}: a value repeats (or is the config's own "
            f"{cur.key}={own!r}, the last stage); give each stage once"
        )
    return [*out, own]


def n_stages(cfg: Config) -> int:
    """How many stages cfg's run has (1 without a curriculum)."""
    return max(1, len(values(cfg)))


def stage_config(cfg: Config, stage: int) -> Config:
    """The config of a stage (0-based): cfg with ``curriculum.key`` at that stage's value;
    the last stage's is cfg itself."""
    vals = values(cfg)
    if not vals or stage == len(vals) - 1:
        return cfg
    sec, _, name = cfg.curriculum.key.partition(".")
    section = dataclasses.replace(getattr(cfg, sec), **{name: vals[stage]})
    return dataclasses.replace(cfg, **{sec: section})


def restart(state: EvolveState) -> EvolveState:
    """The state a new stage begins from: the best-so-far forgotten (its fitness -inf, its
    generation -1) and an averaging GA's counts of scores reset, so that each genome's
    next score, on the new terrain, replaces its mean; everything else as it was."""
    st = state.strategy
    if hasattr(st, "evaluations"):
        st = st.replace(evaluations=jnp.zeros_like(st.evaluations))
    return state._replace(
        strategy=st,
        best_fitness=jnp.full_like(state.best_fitness, -jnp.inf),
        best_generation=jnp.full_like(state.best_generation, -1),
    )


def _get(cfg: Config, key: str) -> Any:
    sec, _, name = key.partition(".")
    return getattr(getattr(cfg, sec), name)
