"""What every engine takes and gives: genomes and starts in, episode results out.

An engine runs P genomes, each from K starts (``rollout.Start``; the same K for every
genome, or each genome's own with a leading P axis), every episode the model's control
step (``step.Model.step``) on its own physics.  ``run`` returns an ``Evaluation``:
the ``rules.Summary`` of each episode, and with ``record`` the per-step
``rollout.Trajectory``.  Two engines exist (``NAMES``): "mjx" and "native".
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import numpy as np

from quadstep import constants
from quadstep.model import rollout, rules, success

NAMES = constants.ENGINES
"""The engines: "mjx" (MJX, compiled by XLA: the engine on accelerators) and "native"
(MuJoCo's C engine, ``mujoco.batch``, with the model's step compiled into its threads)."""


class Evaluation(NamedTuple):
    """Numpy results of a batch of episodes: summary fields (..., ) and, where recorded,
    trajectory fields (..., T, ...), with the batch's leading axes ((K,) or (P, K))."""

    summary: rules.Summary
    trajectory: rollout.Trajectory | None = None

    @property
    def success(self) -> np.ndarray:
        """bool (...): each episode crossed the step and reached the goal upright."""
        return success.episode_success(self.summary)

    def climb_orders(self) -> list[tuple[str, ...]]:
        """Per episode (a batch of K), the legs in the order their feet first stood on the
        step's top (contact with its face is not climbing); legs that never did are left out."""
        return [success.order_from_first_steps(f) for f in np.asarray(self.summary.foot_on_step)]


class Engine(Protocol):
    """An engine built for a batch of ``population`` genomes x ``starts`` starts."""

    name: str
    population: int
    starts: int

    def run(self, genomes: Any, starts: rollout.Start) -> Evaluation:
        """genomes (P, G) with P <= population; starts with K <= starts (or (P, K)):
        an ``Evaluation`` with leading axes (P, K)."""
        ...


def resolve(name: str) -> str:
    """The engine ``rollout.engine`` names: "auto" is "native" on a CPU (where
    ``python -m quadstep.bench`` measures it faster), "mjx" elsewhere."""
    if name != "auto":
        return name
    return "native" if jax.default_backend() == "cpu" else "mjx"


def check_batch(
    engine: Engine, genomes: np.ndarray, starts: rollout.Start, n_genes: int
) -> tuple[int, int, bool]:
    """(P, K, own) of a batch for ``engine``, or ValueError saying what shape it needs;
    own: each genome has its own starts (a leading P axis)."""
    g = np.asarray(genomes)
    if g.ndim != 2 or g.shape[1] != n_genes or not 1 <= g.shape[0] <= engine.population:
        raise ValueError(
            f"genomes of shape {g.shape}: this {engine.name} engine runs (P, {n_genes}) with "
            f"1 <= P <= {engine.population}"
        )
    q = np.shape(starts.qpos)
    own = len(q) == 3
    k = q[1] if own else q[0]
    if (own and q[0] != g.shape[0]) or not 1 <= k <= engine.starts:
        raise ValueError(
            f"starts.qpos of shape {q}: this {engine.name} engine runs K <= {engine.starts} starts "
            f"(K, nq), or each genome's own ({g.shape[0]}, K, nq)"
        )
    return g.shape[0], k, own
