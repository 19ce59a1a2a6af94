"""The native training engine: a generation's episodes on ``mujoco.batch``, the
controller and the episode rules in NumPy over the whole batch.

What a good engineer would write on a CPU: native MuJoCo (float64, every core)
steps all P x K episodes of a generation, and between two physics steps one
vectorised NumPy pass runs the same code the MJX scan runs, with ``xp=numpy``
and leading (P, K) axes: ``controller.observe`` / ``controller.step`` (the
7-16-16 ANN, the CPGs' Euler steps) and ``rollout.EpisodeRules``.  No JAX call
happens inside the episode; the GA (ask, tell, the best-so-far, the metrics)
stays the jitted ``evolve.Evolver`` generation, which reaches this engine
through one ``jax.pure_callback`` per generation (``make_evaluate``).

One control step, in the order of the MJX scan body (``rollout.make_rollout``):

    read sensordata, foot sites -> rules.update -> controller.step
    -> write ctrl -> Batch.step (the running episodes) -> discard unstable steps (rollout.sane)

Only the episodes still running are stepped: the rules no longer read the physics of one
that fell or arrived (``EpisodeRules.running``), so the summary is that of stepping all
of them to the end, for a fraction of the physics.

Contacts are not read: a generation's figures (fitness, distances, reached,
fallen, unstable) do not depend on them; ``foot_on_step`` and ``steps_to_cross``
are -1 here.  The judgement of a run, which needs them, records its episodes
with ``quadstep.core.native`` and MJX.  The controller and the rules run in
float32, as in MJX, on the float64 state rounded to float32.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import mujoco
import mujoco.batch
import numpy as np

from quadstep.core import ann, controller, cpg, rollout, terrain

if TYPE_CHECKING:
    from quadstep.core.config import Config
    from quadstep.core.world import World

STATE_FIELDS = ("qpos", "qvel", "qacc_warmstart", "time")
"""State fields saved before each step, to put back where a step is discarded."""


class NativeRollout:
    """A ``mujoco.batch.Batch`` of P x K episodes and the NumPy closed loop around it.

    Build once (the batch and its bound arrays are reused) and call ``run`` once
    per generation.  After a run, ``timing`` holds its seconds in the controller
    and rules (NumPy, with the copy of the state), in the physics (``physics_step``:
    ``Batch.step`` and the stability check) and in the rest.

    Args:
      world, cfg: the world and config (cfg.rollout.episode_seconds sets the steps).
      population, starts: P genomes, each from K starts, per run.
      nthread: batch threads (0: every CPU).
      freeze: step only the episodes still ``running`` (``rollout.EpisodeRules``: the
        rules no longer read a fallen or arrived episode's physics, so the summary is the
        same, bit for bit, as with freeze=False, which steps every episode to the end).
    """

    def __init__(
        self,
        world: World,
        cfg: Config,
        population: int,
        starts: int,
        *,
        nthread: int = 0,
        freeze: bool = True,
    ):
        if population < 1 or starts < 1:
            raise ValueError(
                f"population={population}, starts={starts}: a native batch needs at least one of each"
            )
        self.world, self.cfg = world, cfg
        self.p, self.k, self.n = int(population), int(starts), int(population) * int(starts)
        self.steps = rollout.n_steps(cfg)
        self.rules = rollout.EpisodeRules(world, cfg, xp=np)
        self.batch = mujoco.batch.Batch(world.model, self.n, nthread=nthread)
        b = self.batch
        self._state = {f: b.bind(f) for f in STATE_FIELDS}
        self._ctrl = b.bind("ctrl")
        self._sensordata = b.bind("sensordata")
        self._site_xpos = b.bind("site_xpos")
        self._dt = float(world.model.opt.timestep)
        self.freeze = freeze
        self.timing: dict[str, float] = {}
        self.stepped = 0  # episode-steps the last run simulated (P x K x steps without freeze)

    def run(self, genomes: np.ndarray, starts: rollout.Start) -> rollout.Summary:
        """Every genome from every start.

        Args:
          genomes: (P, n_genes) float32.
          starts: a ``rollout.Start`` of K starts (qpos (K, nq), cpg x and v (K, 8, 2)), the
            same for every genome; or each genome's own, with a leading P axis (qpos
            (P, K, nq), cpg (P, K, 8, 2), terrain (P, K)): a sweep's runs (``quadstep.core.sweep``).

        Returns:
          ``rollout.Summary`` of numpy arrays (P, K).
        """
        world, cfg, rules, (p, k) = self.world, self.cfg, self.rules, (self.p, self.k)
        genomes = np.asarray(genomes, np.float32)
        if genomes.shape != (p, cfg.ann.n_genes):
            raise ValueError(f"genomes have shape {genomes.shape}; this batch runs ({p}, {cfg.ann.n_genes})")
        qpos0 = np.asarray(starts.qpos, np.float64)
        own = qpos0.ndim == 3  # each genome its own starts
        want = ((p,) if own else ()) + (k, world.model.nq)
        if qpos0.shape != want:
            raise ValueError(f"starts.qpos has shape {qpos0.shape}; this batch runs {want}")
        b, state = self.batch, self._state
        drawn = self._set_terrain(starts.terrain)
        step_x = None if drawn is None else drawn.face_x
        b.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        state["qpos"][:] = np.broadcast_to(qpos0, (p, k, qpos0.shape[-1])).reshape(self.n, -1)
        b.forward()

        params = ann.batched(cfg.ann, genomes)  # (P, ...): each network runs its K episodes
        cpg_state = cpg.CPGState(
            *(
                np.broadcast_to(np.asarray(a, np.float32), (p, *np.shape(a)[int(own) :])).copy()
                for a in starts.cpg
            )
        )
        ep = rules.init(np.float32, (p, k))
        no_top = np.zeros((p, k, 4), bool)
        feet = rules.foot_sites
        t_ctrl = t_phys = 0.0
        self.stepped = 0
        t_run = time.perf_counter()
        with np.errstate(over="ignore", invalid="ignore"):  # a blown-up state is caught below
            for i in range(self.steps):
                t0 = time.perf_counter()
                obs = controller.observe(world, self._sensordata.astype(np.float32).reshape(p, k, -1))
                foot_xyz = self._site_xpos[:, feet].astype(np.float32).reshape(p, k, 4, 3)
                ep, _, _ = rules.update(ep, obs, foot_xyz, no_top, i, step_x)
                extra = controller.sense(world, cfg.ann, obs, foot_xyz, drawn, np)
                cpg_state, ctrl, _ = controller.step(
                    world, cfg.ann, cfg.cpg, params, cpg_state, obs, np, extra
                )
                ids = rules.running(ep).reshape(self.n) if self.freeze else None
                prev = {f: a.copy() for f, a in state.items()}
                self._ctrl[:] = ctrl.reshape(self.n, -1)
                t1 = time.perf_counter()
                blew_up = physics_step(self.batch, state, prev, self._dt, ids)
                self.stepped += self.n if ids is None else int(ids.sum())
                t2 = time.perf_counter()
                ep = rules.mark_unstable(ep, blew_up.reshape(p, k))
                t_ctrl += t1 - t0
                t_phys += t2 - t1
        total = time.perf_counter() - t_run
        self.timing = {"controller": t_ctrl, "physics": t_phys, "host": total - t_ctrl - t_phys}
        return rules.summary(ep)

    def _set_terrain(self, drawn: terrain.TerrainParams | None) -> terrain.TerrainParams | None:
        """Give every simulation its start's terrain (K of them, each for the P genomes), or
        the world's back; return the episodes' terrains ((P, K) each), None for the world's."""
        if drawn is None:
            put_terrain(self.batch, self.world, None)
            return None
        pk = terrain.TerrainParams(
            *(np.broadcast_to(np.asarray(a, np.float32), (self.p, self.k)) for a in drawn)
        )
        put_terrain(self.batch, self.world, terrain.TerrainParams(*(a.reshape(self.n) for a in pk)))
        return pk


def make(world: World, cfg: Config, population: int, starts: int, *, nthread: int = 0) -> Any:
    """The native engine ``cfg.rollout.native_controller`` names, for P x K episodes a run:
    ``native_threads.ThreadedRollout`` ("threads"; "auto" where it runs the config) or
    ``NativeRollout`` ("numpy").  Both have ``run``, ``timing`` and ``stepped``."""
    from quadstep.core import native_threads

    if native_threads.chosen(cfg):
        return native_threads.ThreadedRollout(world, cfg, population, starts, nthread=nthread)
    return NativeRollout(world, cfg, population, starts, nthread=nthread)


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


def physics_step(
    batch: mujoco.batch.Batch,
    state: dict[str, np.ndarray],
    prev: dict[str, np.ndarray],
    dt: float,
    ids: np.ndarray | None = None,
) -> np.ndarray:
    """One mj_step of the simulations ``ids`` ((nsim,) bool; None: all) of ``batch``; the
    unstable ones (returned, (nsim,) bool, False for those not stepped) are put back to
    ``prev`` (copies of the bound ``state`` fields ``STATE_FIELDS``)."""
    failed = np.zeros(batch.nsim, bool)
    if ids is not None and not ids.any():
        return failed
    try:
        batch.step(ids=ids)
    except mujoco.batch.SimulationError as e:  # those kept their state; treat as unstable
        failed[np.asarray(e.ids)] = True
    # native MuJoCo resets a simulation whose state diverges (time goes back to ~0);
    # one not stepped keeps its time (masked below)
    reset = state["time"] < prev["time"] + 0.5 * dt
    qpos, qvel = state["qpos"], state["qvel"]
    # the whole batch at once first (a NaN fails it too): per-row checks cost more than the rest
    all_sane = (
        np.abs(qvel).max() < rollout.MAX_SPEED
        and np.abs(qpos[:, :3]).max() < rollout.MAX_EXTENT
        and np.isfinite(qpos).all()
    )
    blew_up = failed | reset if all_sane else failed | reset | ~rollout.sane(qpos, qvel, xp=np)
    if ids is not None:
        blew_up &= ids
    if blew_up.any():
        for f, a in state.items():
            a[blew_up] = prev[f][blew_up]
    return blew_up


def make_evaluate(engine: NativeRollout) -> Any:
    """``evaluate(mx, genomes, starts) -> Summary`` for ``evolve.Evolver``, as
    ``rollout.make_evaluate`` builds for MJX: jit-traceable, the episodes run on the
    host by ``engine`` (mx is not used: the batch holds the model).

    genomes (P, n_genes), starts: K starts; returns Summary (P, K)."""
    import jax

    world, cfg = engine.world, engine.cfg

    def host(genomes, qpos, x, v, *drawn) -> rollout.Summary:
        start = rollout.Start(
            qpos=qpos, cpg=cpg.CPGState(x, v), terrain=terrain.TerrainParams(*drawn) if drawn else None
        )
        summary = engine.run(np.asarray(genomes), start)
        return rollout.Summary(*(np.asarray(a, s.dtype) for a, s in zip(summary, shapes, strict=True)))

    one = rollout.EpisodeRules(world, cfg)  # one episode's summary, in JAX: its shapes and dtypes
    per_episode = jax.eval_shape(lambda: one.summary(one.init(np.float32)))
    shapes = rollout.Summary(
        *(jax.ShapeDtypeStruct((engine.p, engine.k, *s.shape), s.dtype) for s in per_episode)
    )

    def evaluate(mx, genomes, starts: rollout.Start) -> rollout.Summary:
        drawn = () if starts.terrain is None else tuple(starts.terrain)
        return jax.pure_callback(host, shapes, genomes, starts.qpos, starts.cpg.x, starts.cpg.v, *drawn)

    return evaluate


def shard(evaluate: Any, sharding: Any) -> Any:
    """``evaluate`` over a population split along ``sharding``'s mesh (one device per process:
    each process's host runs the episodes of its share), or ``evaluate`` itself for None."""
    if sharding is None:
        return evaluate
    import jax
    from jax.sharding import PartitionSpec as P

    spec = sharding.spec
    # check_vma=False: the callback's outputs carry no varying-manual-axes type
    return jax.shard_map(
        evaluate, mesh=sharding.mesh, in_specs=(P(), spec, P()), out_specs=spec, check_vma=False
    )
