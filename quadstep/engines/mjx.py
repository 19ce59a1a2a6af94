"""The MJX engine: the model's control step scanned over an episode, vmapped over a batch.

``make_rollout`` is one episode: ``mjx.step`` and ``step.Model.step`` in a
``lax.scan``, keeping only the episode's ``State`` (or, with ``record``, every step's
``Trajectory`` row).  ``make_evaluate`` runs P genomes x K starts as one vmapped batch
(the training generation's, split over devices with ``shard_map``); ``MJXEngine`` is the
engine protocol's face (``base.Engine``): one genome from up to n starts, recorded, with
its traced program kept on disk (``quadstep.trace_cache``), or a population.

A step that leaves the state not ``rules.sane`` is discarded (the state stays where it
was), and the rules end the episode there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import _mjx, config, trace_cache
from quadstep._mjx import mjx
from quadstep.engines.base import Evaluation, check_batch
from quadstep.model import ann, rollout, rules, step, terrain

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World


class _Carry(NamedTuple):
    data: Any  # mjx.Data
    state: step.State


def make_rollout(world: World, cfg: Config, record: bool = False) -> Callable[..., Any]:
    """``episode(mx, genome (G,), start) -> Summary`` (with ``record``: ``(Summary, Trajectory)``).

    mx is the mjx.Model (``_mjx.put_model(world.model)``), an argument so that it is not
    baked into the compiled code.  The function is pure and not jitted: vmap and jit it
    where it is used.
    """
    steps = rollout.n_steps(cfg)
    template = _mjx.make_data(_mjx.put_model(world.model))
    model = step.Model(world, cfg)

    def episode(mx: Any, genome: jax.Array, start: rollout.Start) -> Any:
        params = ann.unflatten(cfg.ann, genome)
        dtype = template.qpos.dtype
        drawn = start.terrain
        if drawn is not None:  # this episode's own terrain: new values of the model's fields
            mx = terrain.apply(mx, world, drawn)
        data = mjx.forward(mx, template.replace(qpos=start.qpos.astype(dtype)))
        carry0 = _Carry(data, model.init(start.cpg, dtype))

        def body(c: _Carry, i: jax.Array) -> tuple[_Carry, Any]:
            d = c.data
            contact = d._impl.contact
            feet = model.rules.feet_of(contact.geom, contact.dist, contact.pos[:, 2], model.step_top(drawn))
            sensed = model.sensed(d.sensordata, d.site_xpos, feet)
            state, ctrl, rec = model.step(params, drawn, c.state, sensed, i, steps)
            nd = mjx.step(mx, d.replace(ctrl=ctrl.astype(dtype)))
            blew_up = ~rules.sane(nd.qpos, nd.qvel)
            nd = jax.tree.map(lambda new, old: jnp.where(blew_up, old, new), nd, d)
            new = _Carry(nd, model.mark_unstable(state, blew_up))
            if not record:
                return new, None
            return new, rollout.Trajectory(**rec, qpos_joints=d.qpos[7:], qpos=d.qpos)

        final, traj = jax.lax.scan(body, carry0, jnp.arange(steps, dtype=jnp.int32))
        summary = model.summary(final.state)
        return (summary, traj) if record else summary

    return episode


def make_evaluate(world: World, cfg: Config, sharding: Any = None) -> Callable[..., rules.Summary]:
    """``evaluate(mx, genomes (P, G), starts (K, ...)) -> Summary (P, K)``.

    The P*K episodes run as one vmapped batch; with ``sharding`` (a NamedSharding over the
    batch axis) they are split across devices by ``shard_map``: each device scans its own
    slice, with no communication inside the episode loop.  On CPU devices run with
    ``devices.xla_flags`` (YNNPACK fusions off): with them the loop's memory grew with
    every step.
    """
    batched = jax.vmap(make_rollout(world, cfg), in_axes=(None, 0, 0))
    if sharding is not None:
        spec = sharding.spec
        # check_vma=False: MJX's solver builds lax.cond branches whose outputs
        # differ only in their varying-manual-axes type, which shard_map's check rejects
        batched = jax.shard_map(
            batched,
            mesh=sharding.mesh,
            in_specs=(jax.sharding.PartitionSpec(), spec, spec),
            out_specs=spec,
            check_vma=False,
        )

    def evaluate(mx: Any, genomes: jax.Array, starts: rollout.Start) -> rules.Summary:
        g, s = rollout.pair_up(genomes, starts)
        return rollout.unpair(batched(mx, g, s), genomes.shape[0], starts.qpos.shape[0])

    return evaluate


def rollout_key(world: World, cfg: Config) -> dict:
    """What an MJX rollout's trace closes over beyond quadstep's source (``trace_cache``):
    the config but its GA and video sections (which no rollout reads), and the model."""
    sections = {k: v for k, v in config.to_dict(cfg).items() if k not in ("ga", "video")}
    return {"config": sections, "model": trace_cache.model_digest(world.model)}


def default_starts(cfg: Config) -> int:
    """The most starts any of a run's start sets has: one compiled recording serves them all."""
    return max(
        cfg.success.heldout_starts, cfg.rollout.n_starts, cfg.ga.champion_starts, cfg.ga.confirm_starts
    )


class MJXEngine:
    """The MJX engine for ``population`` genomes x up to ``starts`` starts (``base.Engine``).

    With one genome (the default), a recording: every episode's ``Trajectory`` too, its
    traced program kept on disk (10-12 s of tracing on 2 cores that every run's end and
    every evaluate needs); fewer starts than built are padded by repeating the last one,
    so one compiled program serves every start set.  With more genomes, the training
    generation's batch (``make_evaluate``), summaries only.
    """

    name = "mjx"

    def __init__(
        self, world: World, cfg: Config, population: int = 1, starts: int | None = None, *, record: bool | None = None
    ):  # fmt: skip
        self.world, self.cfg = world, cfg
        self.population, self.starts = int(population), int(starts or default_starts(cfg))
        self.record = self.population == 1 if record is None else record
        if self.record and self.population != 1:
            raise ValueError("the MJX engine records one genome at a time: population=1")
        self.mx = _mjx.put_model(world.model)
        if self.record:
            one = make_rollout(world, cfg, record=True)
            self._run = trace_cache.cached_jit(
                jax.vmap(one, in_axes=(None, None, 0)), "analysis", rollout_key(world, cfg)
            )
        else:
            self._run = jax.jit(make_evaluate(world, cfg))

    def run(self, genomes: Any, starts: rollout.Start) -> Evaluation:
        """genomes (P, G) from starts (K, ...): an ``Evaluation`` (P, K)."""
        p, k, own = check_batch(self, genomes, starts, self.cfg.ann.n_genes)
        if own:
            raise ValueError("the MJX engine runs every genome from the same starts")
        pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], self.starts - k, axis=0)])  # noqa: E731
        padded = jax.tree.map(lambda x: pad(jnp.asarray(x)), starts)
        g = jnp.asarray(genomes, jnp.float32)
        if self.record:
            s, t = self._run(self.mx, g[0], padded)
            cut = lambda x: np.asarray(x)[None, :k]  # noqa: E731
            return Evaluation(jax.tree.map(cut, s), jax.tree.map(cut, t))
        g = jnp.concatenate([g, jnp.repeat(g[-1:], self.population - p, axis=0)])
        s = self._run(self.mx, g, padded)
        return Evaluation(jax.tree.map(lambda x: np.asarray(x)[:p, :k], s))

    def evaluate(self, genome: Any, starts: rollout.Start) -> Evaluation:
        """One genome (G,) from starts (K, ...): an ``Evaluation`` (K,)."""
        ev = self.run(np.asarray(genome)[None], starts)
        return jax.tree.map(lambda x: x[0], ev)
