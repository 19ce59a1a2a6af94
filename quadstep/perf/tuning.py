"""``--tuning``: MJX solver settings compared for speed and for the quality of the physics.

Each setting of ``TUNING`` is applied on top of the configured world; for each,
the MJX training step and its native MuJoCo peer are timed side by side
(``timing.measure``), and one gait is run from held-out starts in both engines
to judge the physics: foot penetration, joint overshoot past its range, the
solver's error against a converged solve, the integrator's energy drift, and
the gait's fitness and success.  A reference row runs the same gait on native
MuJoCo with the MJCF as designed and a converged solver.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import jax
import mujoco
import mujoco.batch
import numpy as np

from quadstep import config as config_mod
from quadstep import devices, engines
from quadstep.errors import BenchError
from quadstep.model import ann, rollout, success
from quadstep.model import world as world_mod
from quadstep.perf.timing import measure, prepare_generation

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World

TUNING = (
    ("as configured", ()),
    ("no joint limits", ("world.joint_limits=false",)),
    ("line search 1", ("world.ls_iterations=1",)),
    ("4 contact slots", ("world.max_contacts=4",)),
    ("CG solver", ("world.solver=cg",)),
    (
        "no limits, ls 1, 4 slots",
        ("world.joint_limits=false", "world.ls_iterations=1", "world.max_contacts=4"),
    ),
    (
        "no limits, ls 1, 4 slots, CG",
        ("world.joint_limits=false", "world.ls_iterations=1", "world.max_contacts=4", "world.solver=cg"),
    ),
    ("converged solver (4 / 8)", ("world.iterations=4", "world.ls_iterations=8")),
    ("timestep 0.02 s", ("world.timestep=0.02",)),
)
"""The settings ``--tuning`` compares, each applied on top of the configured one."""

QUALITY_SEED = 12345
"""PRNG seed of the held-out starts the quality runs use (the same for every setting)."""


@dataclass(frozen=True)
class TuningSettings:
    """What the tuning study runs.

    cfg: the configured world and run (each setting goes on top of it).
    genome: (n_genes,) float32, the gait judged; genome_source says where it came from.
    starts: held-out starts per setting.  episode_s: episode length of the quality runs, s.
    settings: indices into ``TUNING`` (empty: all).  repeats: timed calls per figure (median).
    n_devices: MJX devices (None: all).  nthread: native threads (0: one per core).
    """

    cfg: Config
    genome: np.ndarray
    genome_source: str
    starts: int = 8
    episode_s: float = 15.0
    settings: tuple[int, ...] = ()
    repeats: int = 3
    n_devices: int | None = None
    nthread: int = 0


def load_genome(path: str | None, cfg: Config) -> tuple[np.ndarray, str]:
    """(genome (n_genes,) float32, description): a run's best.npz at ``path``, or the prior mean.

    Raises BenchError if the file cannot be read or holds a genome of another size.
    """
    if not path:
        return np.asarray(
            ann.prior_mean(cfg.ann)
        ), "the prior-mean genome (pass --genome RUN/best.npz for an evolved gait)"
    try:
        with np.load(path, allow_pickle=False) as z:
            g = np.asarray(z["genome"], np.float32)
    except (OSError, KeyError, ValueError) as e:
        raise BenchError(
            f"genome={path}: cannot read a genome from it ({e}); pass a run's best.npz"
        ) from None
    if g.shape != (cfg.ann.n_genes,):
        raise BenchError(f"genome={path} has {g.shape} genes; this config needs ({cfg.ann.n_genes},)")
    return g, f"the genome in {path}"


def penetration(world: World, traj: Any) -> np.ndarray:
    """Deepest foot penetration (m) into the floor or the step's top per episode, while active.

    From the recorded foot centres: the surface under a foot is the step's top
    over the platform and the floor elsewhere.  Feet within two radii of the
    step's front edge are left out: there a foot meets the face or the corner,
    not the surface below it.  traj fields (K, T, ...); returns (K,)."""
    w = world.cfg
    r = float(world.model.geom_size[world.foot_geoms[0], 0])
    x, y, z = (traj.foot_pos[..., i] for i in range(3))
    inside = (np.abs(y) <= w.step_width / 2) & (x <= w.step_x + w.step_depth)
    on_step = inside & (x >= w.step_x)
    near_edge = inside & (np.abs(x - w.step_x) < 2 * r)
    surface = np.where(on_step, world.step_height, 0.0)
    pen = np.maximum(0.0, surface + r - z) * (traj.active[..., None] & ~near_edge)
    return pen.max(axis=(1, 2))


def overshoot_deg(world: World, traj: Any) -> np.ndarray:
    """Largest excursion of a joint past its range (deg) per episode, while active: (K,)."""
    m = world.model
    hinge = m.jnt_type == 3  # mjJNT_HINGE, in qpos order after the free joint
    lo, hi = m.jnt_range[hinge].T
    q = traj.qpos_joints
    past = np.maximum(q - hi, lo - q) * traj.active[..., None]
    return np.degrees(np.maximum(past, 0.0).max(axis=(1, 2)))


def solver_error(world: World, traj: Any, steps: int) -> float:
    """Torso error (m) of the engine's physics against a converged native solve.

    The recorded servo targets are replayed open loop in native MuJoCo with 50
    solver and 50 line-search iterations at the same timestep, from the same
    starts; the error is the median over episodes of the largest torso
    distance over the first ``steps`` steps.  traj fields (K, T, ...)."""
    m = copy.deepcopy(world.model)
    m.opt.iterations, m.opt.ls_iterations = 50, 50
    k = traj.qpos.shape[0]
    b = mujoco.batch.Batch(m, k, nthread=0)
    b.bind("qpos")[:] = traj.qpos[:, 0]
    ctrl = np.asarray(traj.ctrl[:, :steps], np.float64)
    out = b.rollout(steps, control=ctrl, control_spec=int(mujoco.mjtState.mjSTATE_CTRL), record=("qpos",))
    ref = out["qpos"][:, :, :3]  # state after each step: traj.qpos[:, 1:]
    got = traj.qpos[:, 1 : steps + 1, :3]
    n = min(ref.shape[1], got.shape[1])
    return float(np.median(np.linalg.norm(ref[:, :n] - got[:, :n], axis=-1).max(axis=1)))


def energy_drift(world: World, seconds: float = 2.0) -> float:
    """Relative change of total energy in passive free flight (native, no actuation,
    damping, gravity or constraints, a random spin) over ``seconds`` s: the
    integrator's drift at this timestep (dimensionless)."""
    m = copy.deepcopy(world.model)
    m.dof_damping[:] = 0.0
    # no constraints (joint limits would dissipate), no actuation, no gravity: energy must stay
    off = mujoco.mjtDisableBit
    m.opt.disableflags |= int(off.mjDSBL_ACTUATION) | int(off.mjDSBL_CONSTRAINT) | int(off.mjDSBL_GRAVITY)
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    m.opt.gravity[:] = 0.0
    d = mujoco.MjData(m)
    d.qpos[2] = 5.0
    rng = np.random.default_rng(0)
    d.qvel[:] = rng.uniform(-1, 1, m.nv) * 2.0
    mujoco.mj_forward(m, d)
    e0 = float(d.energy.sum())
    for _ in range(round(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    return abs(float(d.energy.sum()) - e0) / abs(e0)


def _quality(
    world: World, cfg: Config, label: str, ov: Sequence[str], s: TuningSettings, nthread: int
) -> dict:
    """One setting's quality row: the gait from ``s.starts`` held-out starts in MJX and native.

    Lengths in mm, overshoot in deg, energy drift relative; fitness and success are means.
    """
    k = s.starts
    qcfg = config_mod.replace(cfg, {"rollout.episode_seconds": s.episode_s})
    starts = rollout.sample_starts(world, qcfg, jax.random.key(QUALITY_SEED), k)
    ev_m = engines.make(world, qcfg, 1, k, name="mjx", record=True).evaluate(s.genome, starts)
    ev_n = engines.make(world, qcfg, 1, k, name="native", record=True, nthread=nthread).evaluate(
        s.genome, starts
    )
    t = ev_m.trajectory
    return {
        "setting": label,
        "overrides": list(ov),
        "penetration_mm": 1e3 * float(np.median(penetration(world, t))),
        "native_penetration_mm": 1e3 * float(np.median(penetration(world, ev_n.trajectory))),
        "overshoot_deg": float(np.max(overshoot_deg(world, t))),
        "solver_error_mm": 1e3 * solver_error(world, t, min(100, t.qpos.shape[1] - 1)),
        "energy_drift": energy_drift(world),
        "mjx_unstable": int(ev_m.summary.unstable.sum()),
        "mjx_fitness": float(ev_m.summary.fitness.mean()),
        "native_fitness": float(ev_n.summary.fitness.mean()),
        "mjx_success": float(success.episode_success(ev_m.summary).mean()),
        "native_success": float(success.episode_success(ev_n.summary).mean()),
        "native_unstable": int(ev_n.summary.unstable.sum()),
    }


def _reference(s: TuningSettings, nthread: int) -> dict:
    """The gait in reference physics: native MuJoCo, the MJCF as designed, a converged solver.

    Returns fitness (mean E), success (rate) and unstable (episodes).
    """
    ref_cfg = config_mod.override(
        s.cfg,
        [
            "world.iterations=50",
            "world.ls_iterations=50",
            "world.joint_limits=true",
            "world.max_contacts=0",
            "world.solver=newton",
            f"rollout.episode_seconds={s.episode_s}",
        ],
    )
    ref_world = world_mod.load(ref_cfg.world)
    ref_starts = rollout.sample_starts(ref_world, ref_cfg, jax.random.key(QUALITY_SEED), s.starts)
    ev_r = engines.make(ref_world, ref_cfg, 1, s.starts, name="native", nthread=nthread).evaluate(
        s.genome, ref_starts
    )
    return {
        "fitness": float(ev_r.summary.fitness.mean()),
        "success": float(success.episode_success(ev_r.summary).mean()),
        "unstable": int(ev_r.summary.unstable.sum()),
    }


def _table(quality: list[dict], rows: list[dict], reference: dict, log: Callable[[str], Any]) -> None:
    """Add each setting's speed to its quality row, and log the tuning table and the reference."""
    by = {r["engine"]: r for r in rows}
    head = (
        f"{'setting':<42} {'MJX k/s':>8} {'native':>7} {'ratio':>6} {'pen mm mjx/nat':>15} {'past range':>10} "
        f"{'solver err':>10} {'E drift':>8} {'E mjx/nat':>11} {'success mjx/nat':>15}"
    )
    log("\n" + head)
    for q in quality:
        mj, nt = by[f"mjx|{q['setting']}"], by[f"native|{q['setting']}"]
        q.update(
            mjx_env_steps_per_s=mj["env_steps_per_s"],
            native_env_steps_per_s=nt["env_steps_per_s"],
            mjx_env_steps_per_cpu_s=mj["env_steps_per_cpu_s"],
            native_env_steps_per_cpu_s=nt["env_steps_per_cpu_s"],
            mjx_over_native=mj["env_steps_per_s"] / nt["env_steps_per_s"],
            mjx_compile_s=mj["compile_s"],
        )
        pen = f"{q['penetration_mm']:.1f}/{q['native_penetration_mm']:.1f}"
        fit = f"{q['mjx_fitness']:.0f}/{q['native_fitness']:.0f}"
        ok = f"{q['mjx_success']:.2f}/{q['native_success']:.2f}"
        log(
            f"{q['setting']:<42} {mj['env_steps_per_s'] / 1e3:8.1f} {nt['env_steps_per_s'] / 1e3:7.1f} "
            f"{q['mjx_over_native']:6.2f} {pen:>15} {q['overshoot_deg']:6.2f} deg "
            f"{q['solver_error_mm']:7.1f} mm {q['energy_drift']:8.1e} {fit:>11} {ok:>15}"
        )
    log(
        f"reference (native, the MJCF as designed, 50 / 50 solver iterations): E {reference['fitness']:.0f}, "
        f"success {reference['success']:.2f}, unstable {reference['unstable']}"
    )


def tuning(s: TuningSettings, log: Callable[[str], Any] = print) -> dict[str, Any]:
    """The tuning study: every chosen setting of ``TUNING``, speed (MJX and native, side by side) and quality.

    Returns the JSON document: tuning (a row per setting: quality and speed),
    tuning_rows (``measure``'s rows), reference (``_reference``) and genome (its source).
    Raises BenchError for a setting index outside ``TUNING``.
    """
    if any(not 0 <= i < len(TUNING) for i in s.settings):
        raise BenchError(f"settings={list(s.settings)}: indices go from 0 to {len(TUNING) - 1}")
    settings = [TUNING[i] for i in s.settings or range(len(TUNING))]
    nthread = s.nthread or devices.cpu_count()
    log(f"tuning: {len(settings)} settings; quality from {s.starts} held-out starts of {s.genome_source}\n")
    items, quality = [], []
    for label, ov in settings:
        cfg = config_mod.override(s.cfg, list(ov))
        world = world_mod.load(cfg.world)
        items.append(prepare_generation(world, cfg, s.n_devices, "mjx")._replace(name=f"mjx|{label}"))
        items.append(prepare_generation(world, cfg, s.n_devices, "native")._replace(name=f"native|{label}"))
        quality.append(_quality(world, cfg, label, ov, s, nthread))
        log(f"  prepared {label}")
    reference = _reference(s, nthread)
    rows = measure(items, s.repeats)
    _table(quality, rows, reference, log)
    return {"tuning": quality, "tuning_rows": rows, "reference": reference, "genome": s.genome_source}
