"""Figures of a run (matplotlib, written as PNG).

fitness_curve: best / mean +- std / best-ever E per generation.
path_top_view: torso paths seen from above, with the step and the goal (paper Fig. 2).
joint2_angles: joint-2 angle of the front and the hind legs over the steps (Fig. 3).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from quadstep import constants as C  # noqa: E402

COLORS = {"FL": "tab:blue", "FR": "tab:orange", "HL": "tab:green", "HR": "tab:red"}


def fitness_curve(metrics: Sequence[dict], path: str | Path) -> Path:
    """Plot per-generation fitness from metrics rows (dicts with generation, best, mean, std, best_ever)."""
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
    ax.set_ylabel("fitness E (eq. 9, mean over starts)")
    ax.set_title("Evolution of fitness")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def draw_world(ax, world) -> None:
    """Step (platform, hatched) and goal (grey disc) on a top-view axis."""
    cfg = world.cfg
    ax.add_patch(
        plt.Rectangle(
            (cfg.step_x, -cfg.step_width / 2),
            cfg.step_depth,
            cfg.step_width,
            facecolor="0.9",
            edgecolor="none",
            zorder=0,
        )
    )
    ax.axvline(cfg.step_x, color="0.3", ls="--", lw=1, label=f"step ({world.step_height * 100:.1f} cm)")
    ax.add_patch(plt.Circle((cfg.goal_x, cfg.goal_y), cfg.goal_radius, color="0.5", alpha=0.6, label="goal"))
    ax.plot(*world.start_pos[:2], "k^", ms=7, label="start")


def path_top_view(
    world, pos: np.ndarray, active: np.ndarray | None, path: str | Path, title: str = ""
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
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
