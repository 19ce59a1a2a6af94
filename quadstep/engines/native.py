"""The native engine: episodes on ``mujoco.batch``, the model's step inside MuJoCo's threads.

Every episode is a simulation of one ``mujoco.batch.Batch`` (float64, every core), and
its control step runs in MuJoCo's control callback (``mjcb_control``), which each
``mj_step`` calls on its own simulation, inside the batch's threads.  The callback's
kernel is the model's step itself, generated from its JAX source and compiled with numba
(``native_kernels``): nothing of the model is written a second time.

An episode's state lives in its own row of a float64 array the engine holds
(``native_kernels.Row``); its simulation's ``userdata`` holds only that row's address
(and its record's and the kernels' constants'), so MuJoCo's reset of a simulation that
blew up (which zeroes userdata) leaves the episode as it was at its last good step, and
the host marks it unstable (``rules.Rules.mark_unstable``, as the other engine does for a
step it discards).

A chunk of ``CHUNK`` steps of every running episode is one ``Batch.step(nstep=CHUNK)``
call; between chunks the episodes no longer running are left out (``ids``), and once none
runs the batch stops: the rules no longer read an ended episode's physics (``update``
changes nothing once it has ended), so its summary is that of stepping it to the end.
With ``record``, every episode is stepped to the end and each step's ``Trajectory`` row is
written into the engine's record array.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import mujoco
import mujoco.batch
import numpy as np
from jax.sharding import PartitionSpec as P

from quadstep.engines import native_kernels as nk
from quadstep.engines.base import Evaluation, check_batch
from quadstep.model import cpg, rollout, rules, terrain
from quadstep.model import world as world_mod

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World

CHUNK = 25
"""Steps per ``Batch.step`` call: an episode that ends runs on at most this many steps."""


def put_terrain(batch: mujoco.batch.Batch, world: World, params: terrain.TerrainParams | None) -> None:
    """Set each simulation's terrain (params (nsim,) each) as per-simulation model fields
    (``terrain.model_fields``: the same fields, bit for bit, as that terrain's compiled
    world); None: the world's own (the compiled fields back, where a run had drawn some)."""
    if params is None:
        if batch.expanded(terrain.FIELDS[0]) is not None:
            for f in terrain.FIELDS:
                batch.expand(f)[:] = getattr(world.model, f)
        return
    for f, values in terrain.model_fields(world, params).items():
        batch.expand(f)[:] = values


class NativeEngine:
    """The native engine for ``population`` genomes x ``starts`` starts (``base.Engine``).

    Build once (the batch, its bound arrays and the compiled kernels are reused) and ``run``
    once a batch.  After a run, ``timing`` holds its seconds in the physics (``Batch.step``,
    the controller inside it) and on the host, and ``stepped`` the episode-steps simulated.

    Args:
      world, cfg: the world and config.
      population, starts: the batch's genomes and starts (smaller batches are padded).
      record: also record every step's ``Trajectory`` (every episode stepped to the end).
      nthread: batch threads (0: every CPU).
      freeze: step only the episodes still running (False steps every one to the end: the
        same summary, a benchmark's count of simulated steps).
    """

    name = "native"

    def __init__(
        self, world: World, cfg: Config, population: int, starts: int, *, record: bool = False,
        nthread: int = 0, freeze: bool = True,
    ):  # fmt: skip
        if population < 1 or starts < 1:
            raise ValueError(
                f"population={population}, starts={starts}: a native batch needs at least one of each"
            )
        self.world, self.cfg = world, cfg
        self.population, self.starts = int(population), int(starts)
        self.n = self.population * self.starts
        self.steps = rollout.n_steps(cfg)
        self.record, self.freeze = record, freeze and not record
        self.mj_model = world_mod.load(world.cfg, nuserdata=nk.USERDATA).model  # the same physics
        if self.mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
            raise ValueError("the native engine needs one mj_forward per step; RK4 makes four")
        kernels = self._kernels = nk.build(world, cfg)
        self.spec, self._k, self._c = kernels.spec, kernels.module, kernels.consts
        self.batch = mujoco.batch.Batch(self.mj_model, self.n, nthread=nthread)
        b = self.batch
        self._qpos, self._qvel, self._ud = b.bind("qpos"), b.bind("qvel"), b.bind("userdata")
        self.rows = np.zeros((self.n, self.spec.row.size))
        n_rec = self.spec.record.size
        self.records = np.zeros((self.n, self.steps if record else 1, n_rec))
        self.timing: dict[str, float] = {}
        self.stepped = 0

    def run(self, genomes: Any, starts: rollout.Start) -> Evaluation:
        """genomes (P, G) from starts (K, ...) or each genome's own (P, K, ...): an
        ``Evaluation`` (P, K), with the trajectories where the engine records."""
        p, k, own = check_batch(self, genomes, starts, self.cfg.ann.n_genes)
        if starts.terrain is not None and not self.cfg.rollout.random_terrain:
            raise ValueError(
                "these starts each draw their own terrain: build the native engine with a config of "
                "rollout.random_terrain=true (its kernels read an episode's terrain)"
            )
        t_run = time.perf_counter()
        self._set_up(np.asarray(genomes, np.float32), starts, own)
        t_step = self._step_all()
        summary = nk.summaries(self._kernels, self.rows)
        traj = self._trajectories() if self.record else None
        cut = lambda x: x.reshape((self.population, self.starts) + x.shape[1:])[:p, :k]  # noqa: E731
        self.timing = {"physics": t_step, "host": time.perf_counter() - t_run - t_step}
        return Evaluation(jax.tree.map(cut, summary), None if traj is None else jax.tree.map(cut, traj))

    def evaluate(self, genome: Any, starts: rollout.Start) -> Evaluation:
        """One genome (G,) from starts (K, ...): an ``Evaluation`` (K,)."""
        return jax.tree.map(lambda x: x[0], self.run(np.asarray(genome)[None], starts))

    def _set_up(self, genomes: np.ndarray, starts: rollout.Start, own: bool) -> None:
        """Every simulation's episode: its state at the start, its row and its userdata."""
        P, K, spec = self.population, self.starts, self.spec
        p = genomes.shape[0]
        full = lambda a: _pad(np.asarray(a), p, own, P, K)  # noqa: E731
        qpos = full(starts.qpos)
        x, v = full(starts.cpg.x), full(starts.cpg.v)
        drawn = None
        if starts.terrain is not None:
            drawn = terrain.TerrainParams(*(full(a).reshape(self.n) for a in starts.terrain))
        elif self.cfg.rollout.random_terrain:  # a batch on the world's own terrain
            w = self.world.cfg
            drawn = terrain.TerrainParams(np.full(self.n, w.step_height_ratio), np.full(self.n, w.step_x))
        g = np.concatenate([genomes, np.repeat(genomes[-1:], P - p, axis=0)])
        n = self.n
        cpgs = cpg.CPGState(x.reshape(n, cpg.N_CPG, 2), v.reshape(n, cpg.N_CPG, 2))
        self.rows[:] = nk.initial_rows(spec, cpgs, np.repeat(g, K, axis=0), self.steps, drawn)
        b = self.batch
        put_terrain(b, self.world, None if starts.terrain is None else drawn)
        b.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[:] = qpos.reshape(n, -1)
        b.forward()
        ud = self._ud
        ud[:, 0] = nk.LIVE
        ud[:, 1] = self.rows.ctypes.data + 8 * self.rows.shape[1] * np.arange(n)
        per_sim = self.records.shape[1] * self.records.shape[2] * 8
        ud[:, 2] = self.records.ctypes.data + per_sim * np.arange(n)
        ud[:, 3] = 8 * self.records.shape[2] if self.record else 0.0
        ud[:, 4] = self._c["step"].ctypes.data
        ud[:, 5] = self._c["contact"].ctypes.data

    def _step_all(self) -> float:
        """Every episode to its end (or, with freeze, until none runs); the physics' seconds."""
        ud, t_step, self.stepped = self._ud, 0.0, 0
        previous = mujoco.get_mjcb_control()
        mujoco.set_mjcb_control(self._k.control.ctypes)
        try:
            for start in range(0, self.steps, CHUNK):
                running = self._running()
                if self.freeze and not running.any():
                    break
                ids = running if self.freeze else None
                stepped = running if self.freeze else np.ones(self.n, bool)
                nstep = min(CHUNK, self.steps - start)
                failed = np.zeros(self.n, bool)
                t0 = time.perf_counter()
                try:
                    self.batch.step(ids=ids, nstep=nstep)
                except mujoco.batch.SimulationError as e:  # those kept the chunk's start
                    failed[np.asarray(e.ids)] = True
                t_step += time.perf_counter() - t0
                self.stepped += int(stepped.sum()) * nstep
                broken = stepped & (failed | (ud[:, 0] != nk.LIVE))
                if broken.any():  # the physics blew up where the callback could not see it
                    self._k.unstable_rows(self._c["unstable"], self.rows, broken[:, None].astype(np.float64))
                    ud[broken, 0] = 0.0  # the callback leaves them alone
        finally:
            mujoco.set_mjcb_control(previous)
        live = ud[:, 0] == nk.LIVE
        last = self.rows[live]
        self._k.last_rows(self._c["last"], last, np.ascontiguousarray(self._qpos[live]),
                          np.ascontiguousarray(self._qvel[live]))  # fmt: skip
        self.rows[live] = last
        return t_step

    def _running(self) -> np.ndarray:
        out = np.zeros((self.n, 1))
        self._k.running_rows(self._c["running"], self.rows, out)
        return out[:, 0] != 0

    def _trajectories(self) -> rollout.Trajectory:
        traj = self.spec.record.unpack_rows(self.records)
        done = self.rows[:, nk.leaf_offset(self.spec.row, "step")].astype(int)
        for n in np.flatnonzero(done < self.steps):  # the physics blew up: its last good step on
            for leaf in traj:
                leaf[n, done[n] :] = leaf[n, max(done[n] - 1, 0)]
            traj.active[n, done[n] :] = False
        return traj


def _pad(a: np.ndarray, p: int, own: bool, P: int, K: int) -> np.ndarray:
    """A start field (k, ...), or each of p genomes' own (p, k, ...), as (P, K, ...): the last
    start's and the last genome's repeated to fill the batch."""
    a = a if own else np.broadcast_to(a, (p,) + a.shape)
    k = a.shape[1]
    a = np.concatenate([a, np.repeat(a[:, -1:], K - k, axis=1)], axis=1)
    return np.concatenate([a, np.repeat(a[-1:], P - p, axis=0)], axis=0)


def traced(engine: NativeEngine, runs: int | None = None) -> Any:
    """``evaluate(mx, genomes (P, G), starts (K, ...), go=True) -> Summary (P, K)`` for the
    jitted generation (``evolve.generation``): one ``jax.pure_callback`` in which ``engine``
    runs the episodes on the host (mx is not used: the batch holds the model).  With
    ``runs`` (a sweep), the function is vmapped over R runs, and the callback runs each run
    whose ``go`` is True in turn, in the engine's batch of one run: the very batch a single
    run computes (a frozen run's summary is zeros)."""
    shapes = jax.tree.map(
        lambda s: jax.ShapeDtypeStruct((engine.population, engine.starts, *s.shape), s.dtype),
        engine.spec.summary,
    )

    def one(genomes, qpos, x, v, drawn) -> rules.Summary:
        start = rollout.Start(
            qpos=qpos, cpg=cpg.CPGState(x, v), terrain=terrain.TerrainParams(*drawn) if drawn else None
        )
        s = engine.run(np.asarray(genomes), start).summary
        return rules.Summary(*(np.asarray(a, t.dtype) for a, t in zip(s, shapes, strict=True)))

    def host(go, genomes, qpos, x, v, *drawn) -> rules.Summary:
        if runs is None:
            return one(genomes, qpos, x, v, drawn)
        out = [
            one(genomes[r], qpos[r], x[r], v[r], [a[r] for a in drawn]) if go[r]
            else rules.Summary(*(np.zeros(t.shape, t.dtype) for t in shapes))
            for r in range(runs)
        ]  # fmt: skip
        return rules.Summary(*(np.stack(f) for f in zip(*out, strict=True)))

    def evaluate(mx: Any, genomes: Any, starts: rollout.Start, go: Any = True) -> rules.Summary:
        drawn = () if starts.terrain is None else tuple(starts.terrain)
        return jax.pure_callback(
            host, shapes, jnp.asarray(go), genomes, starts.qpos, starts.cpg.x, starts.cpg.v, *drawn,
            vmap_method="broadcast_all",
        )  # fmt: skip

    return evaluate


def shard(evaluate: Any, sharding: Any) -> Any:
    """``evaluate`` over a population split along ``sharding``'s mesh (one device per process:
    each process's host runs the episodes of its share), or ``evaluate`` itself for None."""
    if sharding is None:
        return evaluate

    spec = sharding.spec
    # check_vma=False: the callback's outputs carry no varying-manual-axes type
    return jax.shard_map(
        evaluate, mesh=sharding.mesh, in_specs=(P(), spec, P()), out_specs=spec, check_vma=False
    )
