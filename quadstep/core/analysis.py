"""Evaluating one genome closely: re-runs, held-out starts, recorded trajectories.

Training keeps no trajectories; this module re-runs a genome with the analysis
path (``rollout.make_rollout(record=True)``) from a batch of starts and returns
numpy Summary and Trajectory arrays with a leading start axis.  One compiled
function serves every use, as long as the number of starts is the same
(``Analyser.n``): fewer starts are padded by repeating the last one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import trace_cache
from quadstep.core import rollout, success

if TYPE_CHECKING:
    from quadstep.core.config import Config
    from quadstep.core.world import World


class Evaluation(NamedTuple):
    """Numpy results from n starts: summary fields (n,), trajectory fields (n, T, ...)."""

    summary: rollout.Summary
    trajectory: rollout.Trajectory

    @property
    def success(self) -> np.ndarray:
        """(n,) bool: each episode crossed the step and reached the goal upright."""
        return success.episode_success(self.summary)

    def climb_orders(self) -> list[tuple[str, ...]]:
        """Per episode, the legs in the order their feet first stood on the step's top
        (contact with its face is not climbing); legs that never did are left out."""
        return [success.order_from_first_steps(f) for f in np.asarray(self.summary.foot_on_step)]


def rollout_key(world: World, cfg: Config) -> dict:
    """What an MJX rollout's trace closes over beyond quadstep's source (``trace_cache``):
    the config but its GA and video sections (which no rollout reads), and the model."""
    from quadstep.core import config

    sections = {k: v for k, v in config.to_dict(cfg).items() if k not in ("ga", "video")}
    return {"config": sections, "model": trace_cache.model_digest(world.model)}


class Analyser:
    """Jitted analysis rollouts of one genome from up to ``n`` starts."""

    def __init__(self, world: World, cfg: Config, n: int | None = None):
        from quadstep import _mjx

        self.world, self.cfg = world, cfg
        self.n = n or max(
            cfg.success.heldout_starts, cfg.rollout.n_starts, cfg.ga.champion_starts, cfg.ga.confirm_starts
        )
        self.mx = _mjx.put_model(world.model)
        one = rollout.make_rollout(world, cfg, record=True)
        # its trace (10-12 s on 2 cores) kept on disk: every run's end and every evaluate needs it
        self._run = trace_cache.cached_jit(
            jax.vmap(one, in_axes=(None, None, 0)), "analysis", rollout_key(world, cfg)
        )

    def evaluate(self, genome: np.ndarray | jax.Array, starts: rollout.Start) -> Evaluation:
        """The genome (G,) from each of k <= n starts: summary fields (k,), trajectory (k, T, ...)."""
        k = int(starts.qpos.shape[0])
        if k > self.n:
            raise ValueError(f"{k} starts but this Analyser was built for at most {self.n}")
        pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], self.n - k, axis=0)])  # noqa: E731
        padded = jax.tree.map(pad, starts)
        s, t = self._run(self.mx, jnp.asarray(genome, jnp.float32), padded)
        cut = lambda x: np.asarray(x)[:k]  # noqa: E731
        return Evaluation(jax.tree.map(cut, s), jax.tree.map(cut, t))
