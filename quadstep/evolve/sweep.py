"""Many runs of one shape as one compiled program: R ``evolve.Evolver`` generations, vmapped.

A sweep's runs differ only in their seeds and in values that keep every shape
(``VMAPPED``: our GAs' mutation std and crossover rate); everything else of
their configs is the same (``quadstep.runs.sweeping`` checks it).  The generation is
``Evolver._generation`` itself, vmapped over a leading run axis R with each run's own
keys (``rollout.run_keys(seed)``), strategy params and state, so that run r of a sweep
computes what ``train`` with run r's config and seed computes:

  block(mx, state (R, ...), keys (R,), params (R, ...), live (R,), n_total) -> (state, metrics (T, R, ...))

``live`` freezes a run (a run that stopped at success keeps its state); a block in which
no run is live is skipped.  Episodes: MJX nests the vmap over its own P x K batch (and
its shard_map), and computes a frozen run's episodes too, being one batch, until
``quadstep.runs.sweeping`` re-forms the batch of the live runs; the native engine runs
each live run's P x K episodes in turn, inside one callback, in one run's
``mujoco.batch`` (``engines.native.traced``), and skips the frozen runs'.

Bit for bit (``tests/test_sweep.py``):
- native engine, runs of one config (a seeds sweep): every run is, bit for bit, the run
  ``train`` makes (metrics, best.npz, history, summary, checkpoints).  Keys are
  arguments (vmapped), and threefry, the sorts, the selects and each episode's physics
  and controller do not depend on the batch around them.
- runs whose params differ (``VMAPPED``): the params must then be an argument, where a
  single run compiles them in as constants, and XLA simplifies ``mutation_std * normal``
  with a constant otherwise: mutated genes differ in the last bit (<= 6e-8 after a block).
  Runs that share their params get them as constants, as a single run does.
- MJX: the episodes under a second vmap axis differ from a single run's in float32's
  last bits (measured on CPU, tiny config, 2 seeds, one block: fitness differences up
  to 2e-6 at E ~ 9, one genome's 0.014, its episode chaotic; the genomes of that block
  the same); flattening the runs into the episode batch (R x P x K, one axis) did not
  remove them (a batch of another size compiles otherwise).  A long MJX run in a sweep
  can therefore select other genomes than alone; the native engine, the default on CPU,
  has no such difference.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import engines
from quadstep.evolve import generation as evolve

VMAPPED = ("ga.mutation_std", "ga.crossover_rate")
"""Config values a sweep's runs may differ in inside the compiled program: our GAs
(``evolve.GAS``) hold them in their strategy params (evosax's strategies bake them in)."""


def stack(trees: list[Any]) -> Any:
    """The pytrees (all of one structure) stacked on a new leading axis."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(a) for a in x]), *trees)


def unstack(tree: Any, r: int) -> Any:
    """Run r of a stacked pytree (numpy leaves)."""
    return jax.tree.map(lambda x: np.asarray(x)[r], jax.device_get(tree))


class SweepEvolver:
    """The compiled block of R runs, built from their R ``Evolver``s (one world, one strategy).

    ``init()`` stacks the runs' generation-0 states; ``block(mx, state, keys, params, live,
    n_total)`` runs ``ga.generations_per_call`` generations of every live run (those at or
    past n_total, or not live, keep their state).  ``keys`` (stacked ``rollout.Keys``) are an
    argument, so one compiled block serves every set of seeds; ``params`` (stacked strategy
    params) too where the runs' params differ, while runs that share theirs (``shared``) get
    them compiled in as constants, as a single run does (bit for bit: see the module).
    """

    def __init__(self, evolvers: list[evolve.Evolver]):
        if not evolvers:
            raise ValueError("a sweep needs at least one run")
        self.evolvers, first = evolvers, evolvers[0]
        self.runs, self.cfg, self.engine, self.replicated = (
            len(evolvers),
            first.cfg,
            first.engine,
            first.replicated,
        )
        self.keys = stack([ev.keys for ev in evolvers])
        self.params = stack([ev.params for ev in evolvers])
        self.shared = all(
            all(
                np.array_equal(x, y)
                for x, y in zip(jax.tree.leaves(ev.params), jax.tree.leaves(first.params), strict=True)
            )
            for ev in evolvers
        )
        if self.engine == "native":
            # one run's batch, run R times a generation: a batch of R x P x K episodes ran
            # at 161k env-steps/s against 200-213k for 512 (measured, 2 cores: its states
            # leave the caches), and each run's episodes are then its own run's batch
            self.evaluate, self.native = engines.generation(first.world, first.cfg, "native", runs=self.runs)
        else:
            # vmapped over runs with the rest of the generation (around its shard_map): MJX's
            # float32 episodes then differ from a single run's in the last bits (see the module)
            self.evaluate, self.native = first.evaluate, None
        self.block = jax.jit(self._block)

    def model(self) -> Any:
        return self.evolvers[0].model()

    def init(self) -> evolve.EvolveState:
        return stack([ev.init() for ev in self.evolvers])

    def _block(self, mx, es: evolve.EvolveState, keys, params, live, n_total):
        first = self.evolvers[0]

        def one_run(mx, keys, params, es, go):
            # natively a frozen run's episodes are skipped (its generation is thrown away);
            # MJX computes them, being one batch
            evaluate = self.evaluate if self.native is None else functools.partial(self.evaluate, go=go)
            # runs that share their params get them as the constants a single run compiles in:
            # XLA simplifies ``mutation_std * normal`` with a constant std differently (in the
            # last bit) from one with a std that is an argument
            return first._generation(mx, es, keys, first.params if self.shared else params, evaluate)

        generation = jax.jit(jax.vmap(one_run, in_axes=(None, 0, 0, 0, 0)))

        def one(es, _):
            go = live & (es.generation < n_total)  # (R,)

            def step(es):
                new, m = generation(mx, keys, params, es, go)
                keep = lambda a, b: jnp.where(go.reshape(go.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
                return jax.tree.map(keep, new, es), m

            def skip(es):
                _, m = jax.eval_shape(generation, mx, keys, params, es, go)
                return es, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), m)

            return jax.lax.cond(go.any(), step, skip, es)

        es, m = jax.lax.scan(one, es, None, length=self.cfg.ga.block)
        if self.replicated is not None:
            es = jax.lax.with_sharding_constraint(es, self.replicated)
        return es, m
