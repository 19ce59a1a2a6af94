"""The native engine with the controller inside MuJoCo's threads.

``native_rollout.NativeRollout`` runs the controller and the episode rules in NumPy over
the whole batch between two ``Batch.step`` calls: about 0.6 ms a step on one core while
the other waits, and a fixed cost of every batch however small.  Here the same equations
(``controller.step``: the 7-16-16 ANN and the CPGs' Euler steps; ``rollout.EpisodeRules``)
are compiled with numba into MuJoCo's control callback (``mjcb_control``), which every
``mj_step`` calls on its own simulation, inside the batch's threads.  A chunk of
``chunk`` steps of every running episode is then one ``Batch.step(nstep=chunk)`` call:
the controller costs about a microsecond a simulation-step, spread over every core.

Each simulation carries its episode in ``mjData.userdata`` (``Layout``): the bookkeeping
of ``rollout.Episode``, the sensors of the step before (the rules and the controller of
control step i read the state before step i-1 was integrated, as ``mj_step`` leaves its
derived fields in the other engines), the CPG state and its genome's weights.  Between
chunks, the episodes no longer running are left out (``Batch.step(ids=...)``), as the
NumPy engine leaves them out between steps.

What differs from the NumPy engine: the controller and the rules run in float64 (there:
float32, as in MJX), and each episode's arithmetic is its own (there: NumPy's matmul over
the batch rounds by the batch's shape), so a genome's result does not depend on the
batch it ran in.  A simulation whose physics blows up within a chunk keeps the
bookkeeping of the chunk's start (MuJoCo resets its data, userdata too), and is marked
unstable: it scores 0 as in the other engines, its distances are those of up to
``chunk`` steps before.  The optional ANN inputs (``ann.inputs``) are not compiled here:
``native_rollout`` runs them.
"""

from __future__ import annotations

import functools
import math
import time
from typing import TYPE_CHECKING, Any, NamedTuple

import mujoco
import mujoco.batch
import numpy as np

from quadstep import constants as C
from quadstep.core import _mjdata_layout, cpg, rollout, terrain

if TYPE_CHECKING:
    from quadstep.core.config import Config
    from quadstep.core.world import World

CHUNK = 25
"""Steps per ``Batch.step`` call: an episode that ends runs on at most this many steps."""

# userdata, per simulation (float64): the bookkeeping of rollout.Episode, then the
# sensors of the step before, the CPG state, the ANN's scratch and the genome (``Layout``)
MAGIC, STEP, TIME, FIT, ALIVE, REACHED, UNSTABLE, LAST, MIN, CROSSED = range(10)  # CROSSED: 4
TO_GOAL, FACE, OBS = 14, 15, 16
N_OBS = 16
"""OBS: goal xy in the torso frame, step dx, the 4 joint-1 angles, up z, torso xy, heading
xy, the 4 feet's x."""
BOOK = slice(0, OBS)  # the bookkeeping a chunk's start snapshot keeps
LIVE = 1.0  # userdata[MAGIC] of a simulation whose episode is set up (MuJoCo's reset zeroes it)


class Layout(NamedTuple):
    """Where a simulation's state lies in its userdata (start indices)."""

    x: int  # CPG x (16: CPG-major, neuron-minor)
    v: int  # CPG v (16)
    scratch: int  # the ANN's hidden and output units, y (hidden + 32)
    params: int  # the genome (n_genes, ``ann.unflatten``'s order)
    size: int  # nuserdata

    @staticmethod
    def of(hidden: int, n_genes: int) -> Layout:
        x = OBS + N_OBS
        v = x + 2 * cpg.N_CPG
        scratch = v + 2 * cpg.N_CPG
        params = scratch + hidden + 32
        return Layout(x, v, scratch, params, params + n_genes)


def chosen(cfg: Config) -> bool:
    """``rollout.native_controller`` picks this engine ("threads", or "auto" where
    ``supported``); otherwise the native engine is ``native_rollout``'s NumPy loop."""
    mode = cfg.rollout.native_controller
    return mode == "threads" or (mode == "auto" and supported(cfg) is None)


def supported(cfg: Config) -> str | None:
    """Why ``cfg`` cannot run on this engine, or None when it can."""
    if cfg.ann.extra_inputs:
        return f"ann.inputs={cfg.ann.inputs!r} (the optional inputs run in native_rollout only)"
    return None


def _model(world: World, nuserdata: int) -> mujoco.MjModel:
    """The world's model with ``nuserdata`` user slots (the same physics: userdata is
    read by no MuJoCo computation)."""
    from quadstep.core import world as world_mod

    model = world_mod.load(world.cfg, nuserdata=nuserdata).model
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        raise ValueError("the threaded controller needs one mj_forward per step; RK4 makes four")
    return model


class ThreadedRollout:
    """``native_rollout.NativeRollout``'s interface (``run``, ``timing``, ``stepped``) with
    the controller compiled into MuJoCo's threads.  Build once, ``run`` once a batch.

    Args:
      world, cfg: the world and config (``supported(cfg)`` must be None).
      population, starts: P genomes, each from K starts, per run.
      nthread: batch threads (0: every CPU).
      chunk: steps per ``Batch.step`` call (``CHUNK``).
      freeze: step only the episodes still running (as ``NativeRollout``'s freeze; False
        steps every one to the end, the same summary: a bench's count of simulated steps).
    """

    def __init__(
        self, world: World, cfg: Config, population: int, starts: int, *, nthread: int = 0,
        chunk: int = CHUNK, freeze: bool = True,
    ):  # fmt: skip
        why = supported(cfg)
        if why is not None:
            raise ValueError(f"rollout.native_controller='threads' cannot run {why}; use 'numpy'")
        if population < 1 or starts < 1 or chunk < 1:
            raise ValueError(f"population={population}, starts={starts}, chunk={chunk}: each must be >= 1")
        self.world, self.cfg = world, cfg
        self.p, self.k, self.n = int(population), int(starts), int(population) * int(starts)
        self.steps, self.chunk = rollout.n_steps(cfg), int(chunk)
        self.layout = Layout.of(cfg.ann.hidden, cfg.ann.n_genes)
        self.model = _model(world, self.layout.size)
        self.rules = rollout.EpisodeRules(world, cfg, xp=np)
        self.callback = _callback(_constants(world, cfg, self.model, self.layout))
        self.batch = mujoco.batch.Batch(self.model, self.n, nthread=nthread)
        b = self.batch
        self._qpos, self._qvel, self._time = b.bind("qpos"), b.bind("qvel"), b.bind("time")
        self._ud = b.bind("userdata")
        self.freeze = freeze
        self.timing: dict[str, float] = {}
        self.stepped = 0

    def run(self, genomes: np.ndarray, starts: rollout.Start) -> rollout.Summary:
        """Every genome from every start: as ``NativeRollout.run`` (genomes (P, n_genes);
        starts K of them, or each genome's own with a leading P axis); Summary (P, K)."""
        from quadstep.core import native_rollout

        cfg, (p, k), lay = self.cfg, (self.p, self.k), self.layout
        genomes = np.asarray(genomes, np.float32)
        if genomes.shape != (p, cfg.ann.n_genes):
            raise ValueError(f"genomes have shape {genomes.shape}; this batch runs ({p}, {cfg.ann.n_genes})")
        qpos0 = np.asarray(starts.qpos, np.float64)
        own = qpos0.ndim == 3
        want = ((p,) if own else ()) + (k, self.model.nq)
        if qpos0.shape != want:
            raise ValueError(f"starts.qpos has shape {qpos0.shape}; this batch runs {want}")
        b, ud = self.batch, self._ud
        native_rollout.put_terrain(b, self.world, _per_sim(starts.terrain, p, k))
        b.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[:] = np.broadcast_to(qpos0, (p, k, qpos0.shape[-1])).reshape(self.n, -1)
        b.forward()
        ud[:] = 0.0
        ud[:, MAGIC], ud[:, ALIVE] = LIVE, 1.0
        ud[:, LAST] = ud[:, MIN] = self.world.start_distance
        ud[:, TO_GOAL] = -1.0
        face = self.world.cfg.step_x if starts.terrain is None else starts.terrain.face_x
        ud[:, FACE] = np.broadcast_to(np.asarray(face, np.float64), (p, k)).reshape(self.n)
        for col, a in ((lay.x, starts.cpg.x), (lay.v, starts.cpg.v)):
            a = np.asarray(a, np.float32).reshape(((p,) if own else ()) + (k, 2 * cpg.N_CPG))
            ud[:, col : col + 2 * cpg.N_CPG] = np.broadcast_to(a, (p, k, 2 * cpg.N_CPG)).reshape(self.n, -1)
        ud[:, lay.params :] = np.repeat(genomes.astype(np.float64), k, axis=0)

        previous = mujoco.get_mjcb_control()
        t_run, t_step, self.stepped = time.perf_counter(), 0.0, 0
        mujoco.set_mjcb_control(self.callback.ctypes)
        try:
            for start in range(0, self.steps, self.chunk):
                running = self._running()
                if self.freeze and not running.any():
                    break
                book = ud[:, BOOK].copy()
                nstep = min(self.chunk, self.steps - start)
                failed = np.zeros(self.n, bool)
                t0 = time.perf_counter()
                try:
                    b.step(ids=running if self.freeze else None, nstep=nstep)
                except mujoco.batch.SimulationError as e:  # those kept the chunk's start
                    failed[np.asarray(e.ids)] = True
                t_step += time.perf_counter() - t0
                self.stepped += (int(running.sum()) if self.freeze else self.n) * nstep
                self._mend(running & (failed | (ud[:, MAGIC] != LIVE)), book)
        finally:
            mujoco.set_mjcb_control(previous)
        self._last_step()
        self._cap_after_arrival()
        # the controller runs inside the physics' calls: "physics" is both
        self.timing = {"controller": 0.0, "physics": t_step, "host": time.perf_counter() - t_run - t_step}
        return self.rules.summary(self._episode())

    def _running(self) -> np.ndarray:
        """(nsim,) bool: alive and not ended at the goal (``EpisodeRules.running``)."""
        ud = self._ud
        running = ud[:, ALIVE] != 0
        if self.rules.end_at_goal:
            running &= ud[:, REACHED] == 0
        return running

    def _mend(self, broken: np.ndarray, book: np.ndarray) -> None:
        """Simulations that blew up within the chunk (MuJoCo reset them, or the batch
        refused them): the chunk's start bookkeeping, marked unstable (they were running)."""
        if broken.any():
            self._ud[broken, BOOK] = book[broken]
            self._ud[broken, UNSTABLE] = 1.0
            self._ud[broken, ALIVE] = 0.0  # as the next update would make it
            self._ud[broken, MAGIC] = 0.0  # the callback leaves them alone

    def _last_step(self) -> None:
        """The last physics step is checked after it, as ``native_rollout.physics_step`` does."""
        ud, running = self._ud, self._running()
        reset = self._time < ud[:, TIME] + 0.5 * float(self.model.opt.timestep)
        blew_up = (
            running & (ud[:, STEP] >= self.steps) & (reset | ~rollout.sane(self._qpos, self._qvel, xp=np))
        )
        ud[blew_up, UNSTABLE] = 1.0

    def _cap_after_arrival(self) -> None:
        """With at_goal="end" every step after the arrival earns the cap (``EpisodeRules.update``
        scores an arrived episode on, frozen; the callback leaves it alone from the step
        after its arrival, ``STEP``, so those steps are added here)."""
        if not self.rules.end_at_goal:
            return
        ud = self._ud
        arrived = (ud[:, REACHED] != 0) & (ud[:, ALIVE] != 0)
        ud[arrived, FIT] += self.cfg.fitness.cap * (self.steps - ud[arrived, STEP])

    def _episode(self) -> rollout.Episode:
        """The bookkeeping as ``rollout.Episode`` (P, K), in the NumPy engine's dtypes."""
        ud, shape = self._ud, (self.p, self.k)

        def col(i: int | slice, dtype: Any) -> np.ndarray:
            return ud[:, i].astype(dtype).reshape(shape + ud[:, i].shape[1:])

        return rollout.Episode(
            fitness=col(FIT, np.float32),
            alive=col(ALIVE, bool),
            reached=col(REACHED, bool),
            unstable=col(UNSTABLE, bool),
            last_distance=col(LAST, np.float32),
            min_distance=col(MIN, np.float32),
            crossed=col(slice(CROSSED, CROSSED + 4), bool),
            steps_to_goal=col(TO_GOAL, np.int32),
            foot_on_step=np.full(shape + (4,), -1, np.int32),  # contacts are not read (as native_rollout)
        )


def _per_sim(drawn: terrain.TerrainParams | None, p: int, k: int) -> terrain.TerrainParams | None:
    if drawn is None:
        return None
    return terrain.TerrainParams(
        *(np.broadcast_to(np.asarray(a, np.float32), (p, k)).reshape(p * k) for a in drawn)
    )


class _Constants(NamedTuple):
    off: _mjdata_layout.Offsets
    nq: int
    nv: int
    nu: int
    nud: int
    sens: tuple[int, ...]  # goal x, goal y, step dx, j1 x4, up z, pos x, pos y, heading x, heading y
    feet: tuple[int, ...]  # foot site ids (4)
    dt: float
    lay: Layout
    n_in: int
    hidden: int
    ann: tuple[float, ...]  # start distance, angle scale (rad), step scale, sigmoid gain 0.5/T
    j1_limit: tuple[float, ...]
    neuron: tuple[float, ...]  # cpg._neuron_matrix, 16 x 16 row-major
    sign2: tuple[float, ...]
    cpg: tuple[float, ...]  # h/tau, h/tau', u, amp j1 (rad), amp j23 (rad)
    substeps: int
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    rules: tuple[
        float, ...
    ]  # goal x, goal y, radius, foot r, min up z, unit, min denominator, cap, end_at_goal
    sane: tuple[float, float]  # rollout.MAX_SPEED, MAX_EXTENT


def _constants(world: World, cfg: Config, model: mujoco.MjModel, lay: Layout) -> _Constants:
    s = world.sensor
    goal, step = s[C.SENSOR_GOAL].start, s[C.SENSOR_STEP].start
    up, pos, heading = s[C.SENSOR_UP].start, s[C.SENSOR_POS].start, s[C.SENSOR_HEADING].start
    sens = (goal, goal + 1, step, *map(int, world.j1_sensors), up + 2, pos, pos + 1, heading, heading + 1)
    feet = tuple(int(i) for i in world.ids(mujoco.mjtObj.mjOBJ_SITE, C.FOOT_SITES))
    h = world.cfg.timestep / cfg.cpg.substeps
    lo, hi = model.actuator_ctrlrange.T
    f = cfg.fitness
    return _Constants(
        off=_mjdata_layout.offsets(model),
        nq=model.nq,
        nv=model.nv,
        nu=model.nu,
        nud=lay.size,
        sens=tuple(int(i) for i in sens),
        feet=feet,
        dt=float(model.opt.timestep),
        lay=lay,
        n_in=cfg.ann.n_in,
        hidden=cfg.ann.hidden,
        ann=(
            world.start_distance,
            math.radians(cfg.ann.angle_scale_deg),
            cfg.ann.step_scale,
            0.5 / cfg.ann.temperature,
        ),
        j1_limit=tuple(float(x) for x in world.j1_limit),
        neuron=tuple(float(x) for x in cpg._neuron_matrix(cfg.cpg).reshape(-1)),
        sign2=tuple(float(x) for x in cpg.feed_signs(cfg.cpg)),
        cpg=(
            h / cfg.cpg.tau,
            h / cfg.cpg.tau_prime,
            cfg.cpg.u,
            math.radians(cfg.cpg.amp_j1_deg),
            math.radians(cfg.cpg.amp_j23_deg),
        ),
        substeps=cfg.cpg.substeps,
        lo=tuple(float(x) for x in lo),
        hi=tuple(float(x) for x in hi),
        rules=(
            float(world.goal[0]),
            float(world.goal[1]),
            world.cfg.goal_radius,
            float(model.geom_size[world.foot_geoms[0], 0]),
            f.min_up_z,
            f.distance_unit,
            f.min_denominator,
            f.cap,
            1.0 if f.at_goal == "end" else 0.0,
        ),
        sane=(rollout.MAX_SPEED, rollout.MAX_EXTENT),
    )


@functools.lru_cache(maxsize=8)
def _callback(k: _Constants) -> Any:
    """The compiled ``void(const mjModel*, mjData*)`` for these constants (numba cfunc)."""
    from quadstep.core import _threads_kernel  # numba: imported only where this engine runs

    return _threads_kernel.compile(k)
