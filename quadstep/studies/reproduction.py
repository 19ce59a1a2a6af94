"""Reproduce the paper's result over many seeds: does the evolved creature climb the step
and reach the goal, seed after seed?

    python experiments/reproduce_paper.py --seeds 0-9 --out runs/reproduce
    python -m quadstep.reproduce ...   (the same; ``reproduce(cfg, seeds, out)`` from Python)

For each seed it trains with the given config (default: the package's default config),
exactly as ``python -m quadstep.train --seed N --out OUT/seedN`` would, then judges the
best genome from the seed's held-out starts (``success.heldout_starts``, from a key training
never uses) in MJX and
in native MuJoCo (float64 C engine, the same controller), finds the first generation
whose best-so-far genome already succeeded, and reads the climbing order of the legs
from the feet's first contacts with the step's top.  It writes

  OUT/results.csv, OUT/results.md   one row per seed (see COLUMNS)
  OUT/fig2_paths.png                every seed's best path from above, one picture
  OUT/fig3_joint2.png               joint-2 angles, front vs hind legs, of the best seed
  OUT/seedN/                        each seed's run directory

A seed's training is skipped when OUT/seedN already holds a finished run of the same
config (so a killed reproduction can be re-run with the same command), and extended
when that run has fewer generations (``--resume --generations``: the same result as
training it with the longer setting); a run of another config is refused;
``--force`` retrains.
"""

from __future__ import annotations

import collections
import csv
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from quadstep import constants as C
from quadstep.errors import RunError
from quadstep.runs import atomic, rundir

if TYPE_CHECKING:
    from quadstep.core.analysis import Analyser, Evaluation
    from quadstep.core.config import Config
    from quadstep.core.rollout import Start
    from quadstep.core.world import World
    from quadstep.runs.run import Run

WALL = "wall.json"
"""A seed's wall-clock seconds over all its training parts (beside its run files)."""
PAPER_ORDER = C.PAPER_CLIMB_ORDER

COLUMNS = (
    ("seed", "seed"),
    ("success_mjx", "success (MJX, held-out)"),
    ("success_native", "success (native MuJoCo)"),
    ("succeeded", "≥ success.rate"),
    ("first_success_generation", "first success (generation)"),
    ("median_final_distance_m", "final distance (m, median)"),
    ("best_fitness", "best fitness E"),
    ("wall_s", "wall time (s)"),
    ("climb_order", "climb order (most common)"),
    ("paper_order_share", "paper's order share"),
    ("front_hind_j2_ratio", "front/hind joint-2 amplitude"),
)


def parse_seeds(text: str) -> list[int]:
    """'0-9' -> 0..9, '1,4,7' -> [1, 4, 7]; RunError for anything else."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                seeds.extend(range(int(a), int(b) + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        seeds = []
    if not seeds:
        raise RunError(f"seeds={text!r}: give e.g. 0-9 or 1,4,7")
    return seeds


def plan_seed(cfg: Config, run_dir: Path, force: bool) -> str:
    """What to do with a seed's directory: "train" (nothing finished there, or ``force``),
    "keep" (a finished run of this config), "extend" (a finished run of this config
    with fewer generations).  RunError if it holds a run of another config."""
    from quadstep.core import config as config_mod

    if force or not rundir.is_finished(run_dir):
        return "train"
    have = json.loads((run_dir / rundir.CONFIG).read_text())
    want = config_mod.to_dict(cfg)
    diff = config_mod.diff(have, want, ignore=config_mod.EXTENSIBLE)
    if diff:
        raise RunError(
            f"{run_dir} holds a run of another config (run != asked): {'; '.join(diff[:4])}; "
            "pass force=True to retrain it, or another out="
        )
    g_have, g_want = have["ga"]["generations"], want["ga"]["generations"]
    if g_have > g_want:
        raise RunError(
            f"{run_dir} ran {g_have} generations, more than the {g_want} asked; pass force=True to "
            "retrain it, or another out="
        )
    return "extend" if g_have < g_want else "keep"


def train_seed(cfg: Config, seed: int, run_dir: Path, n_devices: int | None, plan: str) -> float | None:
    """Train (or extend) one seed; the wall seconds its run has taken in all (None when kept).

    An extended run continues from its last checkpoint (``--resume --generations``): bit
    for bit the run that was started with the longer setting, and its wall time is the
    sum of both parts."""
    from quadstep.runs import progress, training

    if plan == "keep":
        print(f"seed {seed}: {run_dir} already holds this finished run; keeping it (--force retrains)")
        return None
    before = 0.0
    if plan == "extend":
        before = json.loads((run_dir / WALL).read_text())["wall_s"]
    t0 = time.perf_counter()
    training.train(
        cfg,
        seed,
        run_dir,
        overwrite=plan == "train",
        resume=plan == "extend",
        video=False,
        n_devices=n_devices,
        log=progress.Reporter(mode="lines"),
        argv=[sys.executable, *sys.argv],
    )
    wall = before + time.perf_counter() - t0
    atomic.atomic_write_json(run_dir / WALL, {"wall_s": round(wall, 1)})
    return wall


class Judgement(NamedTuple):
    """A finished run judged as the reproduction does.

    row: the table's row (``COLUMNS``); heldout: the champion's MJX ``Evaluation`` from
    every held-out start (summary (n,), trajectory (n, T, ...)).
    """

    row: dict[str, Any]
    heldout: Evaluation

    def text(self) -> str:
        """The row as aligned 'label  value' lines."""
        shares = ("success_mjx", "success_native", "paper_order_share")
        cell = lambda c: fmt_share(self.row.get(c)) if c in shares else fmt(self.row.get(c))  # noqa: E731
        return "\n".join(f"{label:32s} {cell(c)}" for c, label in COLUMNS)


def judge(run: Run, native: bool = True) -> Judgement:
    """Judge a finished run's champion from its seed's held-out starts, in MJX (and, with
    ``native``, in native MuJoCo); find its first successful generation and its climbing order."""
    import numpy as np

    from quadstep.core import evolve, success
    from quadstep.viz import plots

    an = run.analyser()
    starts = evolve.run_starts(run.world, run.cfg, run.seed, "heldout")
    held = an.evaluate(run.best_genome, starts)
    ok = held.success
    row = {
        "seed": run.seed,
        "success_mjx": float(ok.mean()),
        "succeeded": bool(ok.mean() >= run.cfg.success.rate),
        "median_final_distance_m": float(np.median(held.summary.final_distance)),
        "best_fitness": run.best.fitness,
        "success_native": None,
    }
    if native:
        from quadstep.core import native as native_mod

        nat = native_mod.evaluate(run.world, run.cfg, run.best_genome, starts)
        row["success_native"] = float(success.episode_success(nat.summary).mean())
    row["first_success_generation"] = first_success_generation(run, an, starts)
    orders = [o for o, good in zip(held.climb_orders(), ok, strict=True) if good]
    row.update(climb_order="", paper_order_share=None, front_hind_j2_ratio=None)
    if orders:
        common, _ = collections.Counter(orders).most_common(1)[0]
        row["climb_order"] = "-".join(common)
        row["paper_order_share"] = sum(o == PAPER_ORDER for o in orders) / len(orders)
        t = held.trajectory
        ratios = [plots.amplitude_ratio(t.qpos_joints[i], t.active[i]) for i in np.nonzero(ok)[0]]
        row["front_hind_j2_ratio"] = float(np.median(ratios))
    try:
        row["wall_s"] = json.loads((run.dir / WALL).read_text())["wall_s"]
    except FileNotFoundError:
        row["wall_s"] = run.meta.get("compile_s", 0) + run.meta.get("run_s", 0)
    return Judgement(row, held)


def first_success_generation(run: Run, an: Analyser, starts: Start) -> int | None:
    """The first generation whose best-so-far genome succeeds from the held-out starts.

    Walks best_history.npz (every genome that raised the best-so-far fitness) in order;
    None if none of them succeeds.
    """
    for g, genome, _ in run.history:
        if an.evaluate(genome, starts).success.mean() >= run.cfg.success.rate:
            return int(g)
    return None


def fmt(v: Any) -> str:
    """A table cell: – for None, yes/no, 2 decimals (or none past 100)."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.2f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def fmt_share(v: float | None) -> str:
    return "–" if v is None else f"{v:.0%}"


def write_table(rows: Sequence[dict[str, Any]], out: Path, cfg: Config) -> None:
    """results.csv and results.md in out: one row per seed; the criterion is cfg.success's."""
    import numpy as np

    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[c for c, _ in COLUMNS])
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c) for c, _ in COLUMNS})
    heads = [f"≥ {cfg.success.rate:.0%}" if c == "succeeded" else h for c, h in COLUMNS]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(COLUMNS)]
    shares = ("success_mjx", "success_native", "paper_order_share")
    for r in rows:
        cells = [fmt_share(r.get(c)) if c in shares else fmt(r.get(c)) for c, _ in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    n_ok = sum(bool(r["succeeded"]) for r in rows)
    firsts = [r["first_success_generation"] for r in rows if r["first_success_generation"] is not None]
    walls = [r["wall_s"] for r in rows if r.get("wall_s") is not None]
    lines += [
        "",
        f"**{n_ok} of {len(rows)} seeds succeed** (≥ {cfg.success.rate:.0%} of {cfg.success.heldout_starts} "
        "held-out starts reach the goal over the step, upright).",
        f"Median wall time per seed: {np.median(walls):.0f} s; "
        + (f"median first-success generation: {np.median(firsts):.0f}." if firsts else "no seed succeeded."),
    ]
    (out / "results.md").write_text("\n".join(lines) + "\n")


def write_figures(
    rows: Sequence[dict[str, Any]], helds: dict[int, Evaluation], worlds: dict[int, World], out: Path
) -> None:
    """fig2_paths.png (every seed's best path from above) and fig3_joint2.png (the best seed's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from quadstep.viz import plots

    seeds = [r["seed"] for r in rows]
    world = worlds[seeds[0]]
    fig, ax = plt.subplots(figsize=(8, 5))
    plots.draw_world(ax, world)
    for k, r in enumerate(rows):
        held = helds[r["seed"]]
        ok = held.success
        i = int(np.argmax(ok)) if ok.any() else 0
        act = held.trajectory.active[i]
        p = held.trajectory.pos[i][act] if act.any() else held.trajectory.pos[i][:1]
        color = plt.cm.tab10(k % 10)
        ax.plot(p[:, 0], p[:, 1], color=color, lw=1.4, label=f"seed {r['seed']} ({r['success_mjx']:.0%})")
        ax.plot(p[-1, 0], p[-1, 1], "o", color=color, ms=3)
    ax.set_xlim(-0.3, world.cfg.goal_x + 0.5)
    ax.set_ylim(-0.6, 0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m), toward the goal")
    ax.set_ylabel("y (m)")
    ax.set_title("Best individual of each seed, held-out start, seen from above (cf. paper Fig. 2)")
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig2_paths.png", dpi=130)
    plt.close(fig)

    best = max(rows, key=lambda r: (r["success_mjx"], r["best_fitness"]))
    held = helds[best["seed"]]
    ok = held.success
    i = int(np.argmax(ok)) if ok.any() else 0
    plots.joint2_angles(
        held.trajectory.qpos_joints[i], held.trajectory.active[i], out / "fig3_joint2.png", world.cfg.timestep
    )


def reproduce(
    cfg: Config,
    seeds: Sequence[int],
    out: str | Path,
    *,
    force: bool = False,
    native: bool = True,
    n_devices: int | None = None,
    table_only: bool = False,
    log: Any = print,
) -> list[dict[str, Any]]:
    """Train (or keep, or extend) every seed's run in OUT/seedN, judge each, write the table
    and the figures in out; return the table's rows.  RunError before any training if a
    seed's directory holds a run of another config, or no seed has a finished run."""
    from quadstep.core import config as config_mod
    from quadstep.runs.run import load

    out = Path(out)
    if not table_only:
        plans = {seed: plan_seed(cfg, out / f"seed{seed}", force) for seed in seeds}
        out.mkdir(parents=True, exist_ok=True)
        config_mod.save(cfg, out / rundir.CONFIG)  # the config the seeds were trained with
        for seed in seeds:
            train_seed(cfg, seed, out / f"seed{seed}", n_devices, plans[seed])
    rows, helds, worlds = [], {}, {}
    for seed in seeds:
        d = out / f"seed{seed}"
        if not rundir.is_finished(d):
            log(f"seed {seed}: no finished run in {d}; left out of the table")
            continue
        run = load(d)
        row, helds[seed] = judge(run, native)
        worlds[seed] = run.world
        rows.append(row)
        log(
            f"seed {seed}: success {row['success_mjx']:.0%} (native {fmt(row['success_native'])}), "
            f"first success at generation {fmt(row['first_success_generation'])}, wall {fmt(row['wall_s'])} s"
        )
    if not rows:
        raise RunError(f"no finished seed to tabulate in {out}")
    write_table(rows, out, cfg)
    write_figures(rows, helds, worlds, out)
    return rows
