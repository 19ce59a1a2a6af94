"""Figures of a run (matplotlib, written as PNG).

fitness_curve: best / mean +- std / best-ever E per generation.
path_top_view: torso paths seen from above, with the step and the goal (paper Fig. 2).
joint2_angles: joint-2 angle of the front and the hind legs over the steps (Fig. 3).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from quadstep import atomic
from quadstep import constants as C  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from quadstep.model.world import World

COLORS = {"FL": "tab:blue", "FR": "tab:orange", "HL": "tab:green", "HR": "tab:red"}


def aggregate_label(aggregate: str) -> str:
    """What a genome's fitness is, in words, for ``rollout.aggregate`` ("min", "mean", "qNN")."""
    if aggregate == "min":
        return "worst of its starts"
    if aggregate == "mean":
        return "mean over its starts"
    return f"{aggregate[1:]}th percentile of its starts"


def fitness_curve(metrics: Sequence[dict], path: str | Path, aggregate: str) -> Path:
    """Plot per-generation fitness from metrics rows (dicts with generation, best, mean, std,
    best_ever); ``aggregate``: how each genome's starts became its fitness (``rollout.aggregate``)."""
    g = np.array([m["generation"] for m in metrics])
    best = np.array([m["best"] for m in metrics])
    mean = np.array([m["mean"] for m in metrics])
    std = np.array([m["std"] for m in metrics])
    ever = np.array([m["best_ever"] for m in metrics])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.fill_between(g, mean - std, mean + std, color="tab:blue", alpha=0.2, label="mean ± std")
    ax.plot(g, mean, color="tab:blue", lw=1.5, label="mean")
    ax.plot(g, best, color="tab:orange", lw=1.2, label="best of generation")
    ax.plot(g, ever, color="black", lw=1.0, ls="--", label="best so far")
    ax.set_xlabel("generation")
    ax.set_ylabel(f"fitness E (eq. 9, {aggregate_label(aggregate)})")
    ax.set_title("Evolution of fitness")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def draw_world(ax: Axes, world: World) -> None:
    """The terrain's boxes (the step, stairs or a ramp; darker is higher) and the goal (grey
    disc) on a top-view axis."""
    cfg, m = world.cfg, world.model
    for g in world.terrain_geoms:
        (x, y, _), (sx, sy, _) = m.geom_pos[g], m.geom_size[g]
        top = m.geom_pos[g, 2] + m.geom_size[g, 2]
        shade = 0.96 - 0.06 * min(max(top / max(world.step_height, 1e-9), 0.0), 1.0)  # the top: 0.9
        ax.add_patch(
            plt.Rectangle((x - sx, y - sy), 2 * sx, 2 * sy, facecolor=str(shade), edgecolor="none", zorder=0)
        )
    ax.axvline(cfg.step_x, color="0.3", ls="--", lw=1, label=f"step ({world.step_height * 100:.1f} cm)")
    ax.add_patch(plt.Circle((cfg.goal_x, cfg.goal_y), cfg.goal_radius, color="0.5", alpha=0.6, label="goal"))
    ax.plot(*world.start_pos[:2], "k^", ms=7, label="start")


def path_top_view(
    world: World, pos: np.ndarray, active: np.ndarray | None, path: str | Path, title: str = ""
) -> Path:
    """Top view of torso paths.

    Args:
      pos: (n, T, 3) or (T, 3) torso positions (m).
      active: (n, T) bool, the steps while the episode ran (None: all).
    """
    pos = np.asarray(pos)
    if pos.ndim == 2:
        pos = pos[None]
    active = np.ones(pos.shape[:2], bool) if active is None else np.asarray(active).reshape(pos.shape[:2])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    draw_world(ax, world)
    for i in range(len(pos)):
        p = pos[i][active[i]] if active[i].any() else pos[i][:1]
        ax.plot(p[:, 0], p[:, 1], lw=1.2, alpha=0.8, color=plt.cm.viridis(i / max(len(pos) - 1, 1)))
        ax.plot(p[-1, 0], p[-1, 1], "o", ms=3, color="k")
    cfg = world.cfg
    ax.set_xlim(-0.3, cfg.goal_x + 0.5)
    span = max(0.6, np.abs(pos[..., 1]).max() + 0.2)
    ax.set_ylim(-span, span)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m), toward the goal")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "Paths of the best individual, seen from above (cf. paper Fig. 2)")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def joint2_angles(qpos_joints: np.ndarray, active: np.ndarray | None, path: str | Path, dt: float) -> Path:
    """Joint-2 angles (deg) of front legs (a) and hind legs (b) over the steps.

    Args:
      qpos_joints: (T, 12) joint angles of one episode (rad, actuator order).
      active: (T,) the steps while the episode ran, or None.
    """
    q = np.degrees(np.asarray(qpos_joints))
    t = np.arange(len(q))
    if active is not None and np.asarray(active).any():
        last = int(np.nonzero(np.asarray(active))[0][-1]) + 1
        q, t = q[:last], t[:last]
    j2 = [C.JOINT_NAMES.index(f"{leg}_j2") for leg in C.LEGS]
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True, sharey=True)
    for ax, legs, label in (
        (axes[0], C.FRONT_LEGS, "(a) front legs"),
        (axes[1], C.HIND_LEGS, "(b) hind legs"),
    ):
        for f in legs:
            ax.plot(t, q[:, j2[f]], lw=1, color=COLORS[C.LEGS[f]], label=C.LEGS[f])
        ax.set_ylabel("joint 2 (deg)")
        ax.set_title(label, fontsize=9, loc="left")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel(f"simulation step ({dt * 1000:.0f} ms)")
    fig.suptitle("Joint-2 angle (cf. paper Fig. 3)")
    return _save(fig, path)


def amplitude_ratio(qpos_joints: np.ndarray, active: np.ndarray | None = None) -> float:
    """Front / hind joint-2 amplitude (std over the episode): the paper's Fig. 3 reading."""
    q = np.asarray(qpos_joints)
    if active is not None and np.asarray(active).any():
        q = q[: int(np.nonzero(np.asarray(active))[0][-1]) + 1]
    j2 = [C.JOINT_NAMES.index(f"{leg}_j2") for leg in C.LEGS]
    front = np.mean([q[:, j2[f]].std() for f in C.FRONT_LEGS])
    hind = np.mean([q[:, j2[f]].std() for f in C.HIND_LEGS])
    return float(front / hind) if hind > 0 else float("inf")


def _save(fig, path) -> Path:
    """Write the figure as a PNG atomically (a full disk leaves the old file, never a part of
    a new one) and close it."""
    path = Path(path)
    try:
        fig.tight_layout()
        atomic.atomic_write(path, lambda fh: fig.savefig(fh, dpi=120, format="png"))
    finally:
        plt.close(fig)
    return path


# --- episode analysis: CPG phases, gait, torso motion; population spread -------------------


def _episode_end(active: np.ndarray | None, n: int) -> int:
    """Steps to plot: up to the last active one (all when none or None)."""
    if active is None or not np.asarray(active).any():
        return n
    return int(np.nonzero(np.asarray(active))[0][-1]) + 1


def cpg_phase(signal: np.ndarray) -> np.ndarray:
    """Instantaneous phase (rad, unwrapped) of oscillating signals along axis 0.

    The angle of the analytic signal (FFT Hilbert transform) of the
    mean-removed signal.  Args: signal (T, ...).  Returns (T, ...).
    """
    x = np.asarray(signal, np.float64)
    x = x - x.mean(axis=0, keepdims=True)
    n = x.shape[0]
    spec = np.fft.fft(x, axis=0)
    h = np.zeros(n)
    h[0] = 1.0
    if n % 2 == 0:
        h[n // 2] = 1.0
        h[1 : n // 2] = 2.0
    else:
        h[1 : (n + 1) // 2] = 2.0
    analytic = np.fft.ifft(spec * h.reshape((n,) + (1,) * (x.ndim - 1)), axis=0)
    return np.unwrap(np.angle(analytic), axis=0)


def crawl_lags_deg() -> dict[str, float]:
    """Each leg's swing phase lag behind FL in the crawl (deg): a quarter cycle per place."""
    order = list(C.CRAWL_ORDER)
    i_fl = order.index(C.FL)
    return {C.LEGS[leg]: ((order.index(leg) - i_fl) % 4) * 90.0 for leg in range(4)}


def cpg_phases(
    cpg_y: np.ndarray, active: np.ndarray | None, path: str | Path, dt: float, settle_s: float = 1.0
) -> Path:
    """CPG outputs and their phase relations over one episode.

    (a) swing CPGs (joint 1) and (b) lift CPGs (joints 2-3): y1 - y2, which eqs
    (4)-(5) turn into target angles; (c) each leg's swing phase lag behind FL
    (deg) with the crawl's lags dashed (HR 90, FR 180, HL 270: the legs swing
    one after the other, a quarter cycle apart).

    Args:
      cpg_y: (T, 8, 2) CPG outputs y (``Trajectory.cpg_y[i]``).
      active: (T,) steps while the episode ran, or None.
      dt: seconds per step.  settle_s: phase lags are drawn from this time on
        (the network needs a moment to fall into its rhythm).
    """
    y = np.asarray(cpg_y)[: _episode_end(active, len(cpg_y))]
    diff = y[..., 0] - y[..., 1]
    t = np.arange(len(diff)) * dt
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for ax, off, label in (
        (axes[0], 0, "(a) swing CPGs → joint 1"),
        (axes[1], 4, "(b) lift CPGs → joints 2, 3"),
    ):
        for f in range(4):
            ax.plot(t, diff[:, off + f], lw=1, color=COLORS[C.LEGS[f]], label=C.LEGS[f])
        ax.set_ylabel("y₁ − y₂")
        ax.set_title(label, fontsize=9, loc="left")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=4)
    ax = axes[2]
    if len(diff) >= 8:
        phase = cpg_phase(diff[:, :4])
        lag = np.degrees(phase[:, [C.FL]] - phase) % 360.0
        # the transform's edges are unreliable: skip the settling time and the last 0.25 s
        keep = (t >= min(settle_s, t[-1] / 2)) & (t <= max(t[-1] - 0.25, t[-1] / 2))
        targets = crawl_lags_deg()
        for f in range(4):
            leg = C.LEGS[f]
            if f != C.FL:
                ax.plot(t[keep], lag[keep, f], ".", ms=1.5, color=COLORS[leg], label=f"{leg} measured")
                ax.axhline(targets[leg], color=COLORS[leg], ls="--", lw=1)
    ax.set_ylim(0, 360)
    ax.set_yticks([0, 90, 180, 270, 360])
    ax.set_ylabel("lag behind FL (deg)")
    ax.set_title("(c) swing phase lag behind FL; dashed: the crawl", fontsize=9, loc="left")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=3, markerscale=6)
    axes[2].set_xlabel("time (s)")
    fig.suptitle("CPG outputs and phase relations")
    return _save(fig, path)


def contact_runs(mask: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """(start, duration) in seconds of each run of True in a (T,) bool mask: a gait diagram's bars."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]]).astype(int)
    edges = np.nonzero(np.diff(m))[0]
    return [(a * dt, (b - a) * dt) for a, b in zip(edges[0::2], edges[1::2], strict=True)]


def pitch_deg(heading: np.ndarray) -> np.ndarray:
    """Torso pitch (deg, nose up > 0) from its x axis in the world frame, (..., 3) -> (...)."""
    return np.degrees(np.arcsin(np.clip(np.asarray(heading)[..., 2], -1.0, 1.0)))


def gait_diagram(
    contact_floor: np.ndarray,
    contact_step: np.ndarray,
    active: np.ndarray | None,
    path: str | Path,
    dt: float,
    cross_step: int | None = None,
) -> Path:
    """Which foot is on the ground when: a bar per leg, dark on the floor, coloured on the step.

    Args:
      contact_floor, contact_step: (T, 4) bool, each foot touching the floor / the step.
      active: (T,) steps while the episode ran, or None.
      cross_step: step index at which every foot was on the step (drawn as a line), or None.
    """
    n = _episode_end(active, len(contact_floor))
    floor = np.asarray(contact_floor, bool)[:n]
    step = np.asarray(contact_step, bool)[:n]
    fig, ax = plt.subplots(figsize=(8, 2.8))
    legs = list(range(4))
    for row, f in enumerate(legs):
        y = len(legs) - 1 - row
        ax.broken_barh(contact_runs(floor[:, f], dt), (y - 0.35, 0.7), color="0.25")
        ax.broken_barh(contact_runs(step[:, f], dt), (y - 0.35, 0.7), color=COLORS[C.LEGS[f]])
    ax.set_yticks([len(legs) - 1 - r for r in range(len(legs))], [C.LEGS[f] for f in legs])
    ax.set_xlim(0, n * dt)
    ax.set_xlabel("time (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color="0.25", label="on the floor")]
    handles += [
        plt.Rectangle((0, 0), 1, 1, color=COLORS[C.LEGS[f]], label=f"{C.LEGS[f]} on the step") for f in legs
    ]
    if cross_step is not None and cross_step >= 0:
        handles.append(ax.axvline(cross_step * dt, color="k", ls="--", lw=1, label="all feet on the step"))
    ax.legend(
        handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.3), ncol=6, fontsize=8, frameon=False
    )
    ax.set_title("Gait diagram: bars show when each foot is on the ground (gaps: the foot is in the air)")
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


def torso_motion(
    pos: np.ndarray,
    heading: np.ndarray,
    active: np.ndarray | None,
    path: str | Path,
    dt: float,
    step_x: float,
    step_height: float,
) -> Path:
    """Torso height and pitch over time, with the moment the torso passes the step's face.

    Args:
      pos: (T, 3) torso position (m).  heading: (T, 3) torso x axis in the world
        frame (pitch = asin of its z: nose up positive).
      step_x, step_height: the step's face x and height (m).
    """
    n = _episode_end(active, len(pos))
    pos = np.asarray(pos)[:n]
    pitch = pitch_deg(np.asarray(heading)[:n])
    t = np.arange(n) * dt
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    axes[0].plot(t, pos[:, 2] * 100, color="tab:blue", lw=1.2, label="torso height")
    axes[0].axhline(step_height * 100, color="0.4", ls=":", lw=1, label="step height")
    axes[0].set_ylabel("height above the floor (cm)")
    axes[1].plot(t, pitch, color="tab:purple", lw=1.2, label="pitch (nose up > 0)")
    axes[1].axhline(0, color="0.6", lw=0.8)
    axes[1].set_ylabel("pitch (deg)")
    past = np.nonzero(pos[:, 0] > step_x)[0]
    for ax in axes:
        if len(past):
            ax.axvline(t[past[0]], color="k", ls="--", lw=1, label="torso over the step's face")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    axes[1].set_xlabel("time (s)")
    fig.suptitle("Torso height and pitch")
    return _save(fig, path)


def fitness_spread(metrics: Sequence[dict], path: str | Path, aggregate: str) -> Path:
    """The population's fitness per generation: worst-to-best range, quartiles, median, best.

    metrics rows need generation, best and mean; with worst, q25, median and q75
    (recorded since they were added to metrics.csv) the spread is drawn as
    bands, otherwise as mean ± std.  ``aggregate``: as in ``fitness_curve``.
    """
    g = np.array([float(m["generation"]) for m in metrics])
    col = lambda k: np.array([float(m[k]) for m in metrics])  # noqa: E731
    fig, ax = plt.subplots(figsize=(7, 4))
    if all(k in metrics[0] and metrics[0][k] not in ("", None) for k in ("worst", "q25", "median", "q75")):
        ax.fill_between(g, col("worst"), col("best"), color="tab:blue", alpha=0.12, label="worst – best")
        ax.fill_between(
            g, col("q25"), col("q75"), color="tab:blue", alpha=0.35, label="middle half (25–75 %)"
        )
        ax.plot(g, col("median"), color="tab:blue", lw=1.5, label="median")
    else:
        mean, std = col("mean"), col("std")
        ax.fill_between(g, mean - std, mean + std, color="tab:blue", alpha=0.25, label="mean ± std")
        ax.plot(g, mean, color="tab:blue", lw=1.5, label="mean")
    ax.plot(g, col("best"), color="tab:orange", lw=1.2, label="best")
    ax.set_xlabel("generation")
    ax.set_ylabel(f"fitness E (eq. 9, {aggregate_label(aggregate)})")
    ax.set_title("Population fitness spread per generation")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)
