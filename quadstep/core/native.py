"""Native MuJoCo (the C engine, float64) stepping the same world with the same controller.

What a CPU user would write instead of MJX: ``mujoco.batch.Batch`` steps every
episode on a thread pool (all cores by default), and a closed loop from Python
calls our JAX controller once per control step, jitted over the batch.  Nothing
is implemented twice: the controller is ``quadstep.controller.step``, the
episode rules (eq 9, fall / goal / unstable termination, crossing and the first
touch of the step's top) are ``rollout.EpisodeRules``, and the feet's contacts
with the floor and the step are classified by ``mjx.collision`` run on the
geom poses native MuJoCo reports.  The model is the same compiled MJCF with the
same timestep, solver, iterations and contact pairs.

One control step, in the order of the MJX scan body (``rollout.make_rollout``):
native ``mj_step`` leaves sensors, sites and geom poses one substep behind the
state, as ``mjx.step`` does, so both read the same things at step i:

    read sensordata, site_xpos, geom poses -> rules.update -> controller.step
    -> write ctrl -> Batch.step -> discard unstable steps (rollout.sane)

Precision: the physics is float64 (native MuJoCo); the controller and the
bookkeeping run in JAX's default float32, as in training, on the float64 state
rounded to float32.  A step that native MuJoCo resets itself (its own
instability guard, which rewinds time) or that raises counts as unstable too.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import mujoco
import mujoco.batch
import numpy as np

from quadstep import _mjx
from quadstep._mjx import mjx
from quadstep.core import ann, controller, native_rollout, rollout, terrain

if TYPE_CHECKING:
    from quadstep.core.analysis import Evaluation
    from quadstep.core.config import Config
    from quadstep.core.world import World


class Native:
    """A ``mujoco.batch.Batch`` of ``nsim`` episodes and the jitted controller step for it.

    Build once and call ``run`` many times (the bench does): the batch, its
    bound arrays and the compiled step are reused.  ``run`` takes one genome
    and one start per simulation; ``evaluate`` below makes population x starts.
    After a run, ``timing`` holds its seconds in the controller call (JAX,
    including its dispatch), in the physics (``Batch.step`` and the stability
    check) and on the host (the copies between them).

    Args:
      world, cfg: the world and config (cfg.rollout.episode_seconds sets the steps).
      nsim: simulations in the batch.
      nthread: batch threads (0: every CPU).
      record: also return per-step ``rollout.Trajectory`` arrays.
    """

    def __init__(self, world: World, cfg: Config, nsim: int, *, nthread: int = 0, record: bool = False):
        if nsim < 1:
            raise ValueError(f"nsim={nsim}: a native batch needs at least one simulation")
        self.world, self.cfg, self.nsim, self.record = world, cfg, int(nsim), record
        self.steps = rollout.n_steps(cfg)
        self.timing: dict[str, float] = {}
        self.batch = mujoco.batch.Batch(world.model, self.nsim, nthread=nthread)
        b = self.batch
        self._state = {f: b.bind(f) for f in native_rollout.STATE_FIELDS}
        self._ctrl = b.bind("ctrl")
        self._sensordata = b.bind("sensordata")
        self._site_xpos = b.bind("site_xpos")
        self._geom_xpos = b.bind("geom_xpos")
        self._geom_xmat = b.bind("geom_xmat")

        mx = _mjx.put_model(world.model)
        self.rules = rollout.EpisodeRules(world, cfg)
        # only the geoms that can collide travel to JAX each step
        m = world.model
        pairs = np.concatenate([m.pair_geom1, m.pair_geom2])
        self._cgeoms = np.union1d(pairs, np.nonzero((m.geom_contype | m.geom_conaffinity) != 0)[0])
        self._step = jax.jit(jax.vmap(self._make_one(mx), in_axes=(0,) * 9 + (None,)))
        self._mark = jax.jit(jax.vmap(self.rules.mark_unstable))
        self._summary = jax.jit(jax.vmap(self.rules.summary))

    def _make_one(self, mx):
        world, cfg, rules, record = self.world, self.cfg, self.rules, self.record
        template = _mjx.make_data(mx)
        cgeoms = jnp.asarray(self._cgeoms)

        def one(params, cpg_state, ep, blew_up, sensordata, foot_xyz, gxpos, gxmat, drawn, i):
            """One episode's control step i: sensors (nsensordata,), foot sites (4, 3),
            contact geoms' poses (n, 3) and (n, 9), all float32; its terrain
            (``terrain.TerrainParams`` of scalars) or None for the world's."""
            ep = rules.mark_unstable(ep, blew_up)
            obs = controller.observe(world, sensordata)
            d = template.replace(
                geom_xpos=template.geom_xpos.at[cgeoms].set(gxpos),
                geom_xmat=template.geom_xmat.at[cgeoms].set(gxmat.reshape(-1, 3, 3)),
            )
            m, step_x, step_top = mx, None, None
            if drawn is not None:  # the contacts of this episode's terrain's boxes
                m = terrain.apply(mx, world, drawn)
                step_x, step_top = drawn.face_x, terrain.top(world, drawn, jnp)
            contact = mjx.collision(m, d)._impl.contact
            on_floor, on_step, foot_step_top = rules.contacts(
                contact.geom, contact.dist, contact.pos, step_top
            )
            ep, r, active = rules.update(ep, obs, foot_xyz, foot_step_top, i, step_x)
            extra = controller.sense(world, cfg.ann, obs, foot_xyz, drawn)
            new_cpg, ctrl, out = controller.step(world, cfg.ann, cfg.cpg, params, cpg_state, obs, extra=extra)
            if not record:
                return new_cpg, ep, ctrl, None
            rec = rollout.step_record(obs, ctrl, cpg_state, out, r, active, foot_xyz, on_floor, on_step)
            return new_cpg, ep, ctrl, rec

        return one

    def run(
        self, genomes: np.ndarray, starts: rollout.Start
    ) -> tuple[rollout.Summary, rollout.Trajectory | None]:
        """Run one episode per simulation.

        Args:
          genomes: (nsim, n_genes), one genome per simulation.
          starts: a ``rollout.Start`` with leading axis nsim.

        Returns:
          (Summary of numpy arrays (nsim, ...), Trajectory of numpy arrays
          (nsim, T, ...) or None without ``record``).
        """
        genomes = np.asarray(genomes, np.float32)
        n_genes = self.cfg.ann.n_genes
        if genomes.shape != (self.nsim, n_genes):
            raise ValueError(
                f"genomes have shape {genomes.shape}; this native batch needs ({self.nsim}, {n_genes}): "
                "one genome per simulation"
            )
        qpos0 = np.asarray(starts.qpos, np.float64)
        if qpos0.shape != (self.nsim, self.world.model.nq):
            raise ValueError(
                f"starts.qpos has shape {qpos0.shape}; this native batch needs "
                f"({self.nsim}, {self.world.model.nq}): one start per simulation"
            )
        b, state, dt = self.batch, self._state, float(self.world.model.opt.timestep)
        drawn = (
            None
            if starts.terrain is None
            else terrain.TerrainParams(*(np.asarray(a) for a in starts.terrain))
        )
        if drawn is not None and np.shape(drawn.ratio) != (self.nsim,):
            raise ValueError(
                f"starts.terrain has shape {np.shape(drawn.ratio)}; this native batch needs ({self.nsim},)"
            )
        native_rollout.put_terrain(b, self.world, drawn)
        b.reset()
        state["qpos"][:] = qpos0
        b.forward()

        params = ann.unflatten(self.cfg.ann, jnp.asarray(genomes))
        cpg_state = jax.tree.map(jnp.asarray, starts.cpg)
        dtype = jnp.zeros(()).dtype
        ep = jax.vmap(lambda _: self.rules.init(dtype))(jnp.arange(self.nsim))
        blew_up = np.zeros(self.nsim, bool)
        geoms = self._cgeoms
        recs, qpos_rec = [], []
        t_ctrl = t_phys = 0.0
        t_run = time.perf_counter()
        for i in range(self.steps):
            inputs = (
                self._sensordata.astype(np.float32),
                self._site_xpos[:, self.rules.foot_sites].astype(np.float32),
                self._geom_xpos[:, geoms].astype(np.float32),
                self._geom_xmat[:, geoms].astype(np.float32),
            )
            t0 = time.perf_counter()
            cpg_state, ep, ctrl, rec = self._step(params, cpg_state, ep, blew_up, *inputs, drawn, np.int32(i))
            ctrl = np.asarray(ctrl)
            t1 = time.perf_counter()
            if self.record:
                recs.append(jax.device_get(rec))
                qpos_rec.append(state["qpos"].copy())
            prev = {f: a.copy() for f, a in state.items()}
            self._ctrl[:] = ctrl
            t2 = time.perf_counter()
            blew_up = self._physics_step(prev, dt)
            t_ctrl += t1 - t0
            t_phys += time.perf_counter() - t2
        ep = self._mark(ep, blew_up)
        total = time.perf_counter() - t_run
        self.timing = {"controller": t_ctrl, "physics": t_phys, "host": total - t_ctrl - t_phys}
        summary = jax.tree.map(np.asarray, self._summary(ep))
        if not self.record:
            return summary, None
        traj = {k: np.stack([r[k] for r in recs], axis=1) for k in recs[0]}
        qpos = np.stack(qpos_rec, axis=1)
        traj.update(qpos_joints=qpos[:, :, 7:], qpos=qpos)
        return summary, rollout.Trajectory(**{f: traj[f] for f in rollout.Trajectory._fields})

    def _physics_step(self, prev: dict[str, np.ndarray], dt: float) -> np.ndarray:
        """One mj_step of every simulation; discard (and report, (nsim,) bool) the unstable ones."""
        return native_rollout.physics_step(self.batch, self._state, prev, dt)


def evaluate(
    world: World,
    cfg: Config,
    genome_or_genomes: np.ndarray,
    starts: rollout.Start,
    *,
    record: bool = False,
    nthread: int = 0,
) -> Evaluation:
    """Score genomes from starts with native MuJoCo, as ``analysis.Analyser.evaluate`` does with MJX.

    Args:
      world, cfg: the world and config.
      genome_or_genomes: one genome (n_genes,), or a population (P, n_genes)
        (each genome from every start, like ``rollout.make_evaluate``).
      starts: K starts (``rollout.sample_starts``).
      record: also return the per-step Trajectory.
      nthread: native threads (0: every CPU).

    Returns:
      ``analysis.Evaluation`` of numpy arrays: summary fields (K,) for one
      genome or (P, K) for a population; trajectory fields (K, T, ...) or
      (P, K, T, ...), or None without ``record``.  Each call builds a new batch
      and compiles the controller step (seconds); use ``Native`` to repeat.
    """
    from quadstep.core.analysis import Evaluation

    g = np.asarray(genome_or_genomes, np.float32)
    single = g.ndim == 1
    if g.ndim not in (1, 2) or g.shape[-1] != cfg.ann.n_genes:
        raise ValueError(
            f"genome array of shape {g.shape}: pass one genome ({cfg.ann.n_genes},) "
            f"or a population (P, {cfg.ann.n_genes})"
        )
    g = g[None] if single else g
    p, k = g.shape[0], int(np.shape(starts.qpos)[0])
    flat_g, flat_s = rollout.pair_up(g, starts, xp=np)
    summary, traj = Native(world, cfg, p * k, nthread=nthread, record=record).run(flat_g, flat_s)
    if single:  # (K, ...): one genome's episodes
        return Evaluation(summary, traj)
    return Evaluation(rollout.unpair(summary, p, k), None if traj is None else rollout.unpair(traj, p, k))
