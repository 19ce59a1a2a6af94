"""The judgement of a run's champion: re-run, judged on held-out starts, plotted, filmed;
and the paper's judgement of a finished run in both engines.

``final_evaluation`` re-runs the best genome alone from the starts of the generation that
scored it (the gap to the recorded fitness is reported, not hidden), then from the seed's
held-out starts (success, the paper's Fig. 2 paths and Fig. 3 joint angles), and returns
the summary that becomes summary.json.  ``judge`` (``Run.judge``) judges a finished run as
the paper's reproduction tabulates it: success from the held-out starts in MJX and natively,
the first successful generation, the climbing order, the front/hind joint-2 ratio.
"""

from __future__ import annotations

import collections
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadstep import constants as C
from quadstep import engines
from quadstep.errors import VideoError
from quadstep.model import rollout
from quadstep.runs import rundir
from quadstep.viz import plots
from quadstep.viz import video as video_mod

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.engines.base import Engine, Evaluation
    from quadstep.engines.mjx import MJXEngine
    from quadstep.model.rollout import Start
    from quadstep.model.world import World
    from quadstep.runs.run import Run


def final_evaluation(
    an: MJXEngine,
    seed: int,
    best: rundir.Best,
    out: Path,
    metrics: Sequence[dict] | None = None,
    video: bool = False,
    engine: str = "mjx",
) -> dict[str, Any]:
    """Re-evaluate the champion from its generation's starts with the ``engine`` that
    trained it, judge it (MJX, as every run) from the seed's held-out starts, draw the
    plots (with the run's ``metrics`` rows; None: no plots) and, with ``video``, film it

    Returns the dict that becomes summary.json.
    """
    world, cfg = an.world, an.cfg
    starts = rollout.run_starts(world, cfg, seed, "training", best.generation)
    if engine == "native":
        own_fitness = (
            engines.make(world, cfg, 1, cfg.rollout.n_starts, name="native")
            .evaluate(best.genome, starts)
            .summary.fitness
        )
    else:
        own_fitness = an.evaluate(best.genome, starts).summary.fitness
    re_fit = float(rollout.aggregate(cfg, jnp.asarray(own_fitness)[None])[0])
    held = an.evaluate(best.genome, rollout.run_starts(world, cfg, seed, "heldout"))
    summary = {
        "best_fitness": best.fitness,
        "best_generation": best.generation,
        "start_distance": world.start_distance,
        "reevaluation": {
            "fitness": re_fit,
            "gap": re_fit - best.fitness,
            "engine": engine,
            "note": reevaluation_note(cfg, engine),
        },
        "heldout": heldout_figures(held, cfg.success.rate),
    }
    if cfg.success.robust_starts:
        summary["robust"] = robust_figures(world, cfg, seed, best.genome, an)
    pick = int(np.argmax(held.success)) if held.success.any() else 0
    if metrics:
        _plots(an, held, pick, metrics, out)
    if video:
        summary["video"] = best_video(an, held, pick, out / rundir.VIDEO)
    return summary


def reevaluation_note(cfg: Config, engine: str) -> str:
    """What summary.json's re-run gap means for a run of ``cfg`` trained by ``engine``."""
    what = "the best genome re-run alone from its generation's starts by the engine that trained it"
    if cfg.ga.strategy == "averaging_ga":
        why = (
            "its training fitness is the mean of its scores over every generation that scored it, "
            "each from that generation's starts, so the gap is this one score's distance from that mean"
        )
    elif engine == "native":
        why = "a native episode does not depend on its batch, so the gap is 0"
    else:
        why = "a gap is float32 batch-layout noise amplified by the gait's sensitivity"
    return f"{what}; {why}"


def heldout_figures(held: Evaluation, rate: float) -> dict[str, Any]:
    """summary.json's "heldout": success from the held-out starts (``rate``: the fraction
    that must succeed), distances (m), falls, steps to the goal, the climbing orders (the
    order the feet first stood on the step's top) and the front/hind joint-2 ratio."""
    s, ok = held.summary, held.success
    return {
        "starts": int(len(ok)),
        "successes": int(ok.sum()),
        "success_rate": float(ok.mean()),
        "succeeded": bool(ok.mean() >= rate),
        "median_final_distance": float(np.median(s.final_distance)),
        "mean_fitness": float(s.fitness.mean()),
        "fallen": int(s.fallen.sum()),
        "unstable": int(s.unstable.sum()),
        "median_steps_to_goal": float(np.median(s.steps_to_goal[s.reached])) if s.reached.any() else None,
        "climb_orders": ["-".join(order) for order in held.climb_orders()],
        "front_hind_j2_ratio": plots.amplitude_ratio(
            held.trajectory.qpos_joints[0], held.trajectory.active[0]
        ),
    }


def robust_figures(
    world: World, cfg: Config, seed: int, genome: np.ndarray, an: MJXEngine | None = None
) -> dict[str, Any]:
    """summary.json's "robust": the genome from the ``success.robust_starts`` starts of the
    larger held-out set, in MJX and in native MuJoCo (summaries only); "succeeded" when both
    reach ``success.rate``.  an: an MJX recording engine to use where it holds that many
    starts (no second compile); else one of that size is built."""
    starts = rollout.run_starts(world, cfg, seed, "robust")
    n = cfg.success.robust_starts
    mjx = an if an is not None and an.starts >= n else engines.make(world, cfg, 1, n, name="mjx")
    rates = {
        "mjx": float(mjx.evaluate(genome, starts).success.mean()),
        "native": float(
            engines.make(world, cfg, 1, n, name="native").evaluate(genome, starts).success.mean()
        ),
    }
    return {
        "starts": n,
        "success_mjx": rates["mjx"],
        "success_native": rates["native"],
        "succeeded": bool(min(rates.values()) >= cfg.success.rate),
    }


def _plots(an: MJXEngine, held: Evaluation, pick: int, metrics: Sequence[dict], out: Path) -> None:
    """fitness.png, fitness_spread.png, path.png (every held-out start), joint2.png (start ``pick``)."""
    world, cfg, ok, t = an.world, an.cfg, held.success, held.trajectory
    plots.fitness_curve(metrics, out / "fitness.png", cfg.rollout.aggregate)
    plots.fitness_spread(metrics, out / "fitness_spread.png", cfg.rollout.aggregate)
    title = f"Best individual from {len(ok)} held-out starts: {int(ok.sum())} succeed"
    plots.path_top_view(world, t.pos, t.active, out / "path.png", title=title)
    plots.joint2_angles(t.qpos_joints[pick], t.active[pick], out / "joint2.png", world.cfg.timestep)


def best_video(an: MJXEngine, evaluation: Evaluation, i: int, path: Path) -> dict[str, Any]:
    """Film episode i of an Evaluation to path; what was written, or why not (never raises
    for a missing OpenGL context: a finished run is not lost to its video)."""
    world, cfg = an.world, an.cfg
    t0 = time.perf_counter()
    summary = jax.tree.map(lambda x: x[i], evaluation.summary)
    try:
        video_mod.episode_video(
            world,
            evaluation.trajectory.qpos[i],
            path,
            cfg=cfg.video,
            timestep=world.cfg.timestep,
            active=evaluation.trajectory.active[i],
            summary=summary,
        )
    except (VideoError, ValueError, OSError) as e:
        return {"error": f"no video: {e}"}
    return {"file": path.name, "heldout_start": i, "render_s": round(time.perf_counter() - t0, 1)}


WALL = "wall.json"
"""A seed's wall-clock seconds over all its training parts (beside its run files)."""

COLUMNS = (
    ("seed", "seed"),
    ("success_mjx", "success (MJX, held-out)"),
    ("success_native", "success (native MuJoCo)"),
    ("succeeded", "≥ success.rate"),
    ("robust_mjx", "success (MJX, larger held-out set)"),
    ("robust_native", "success (native, larger held-out set)"),
    ("first_success_generation", "first success (generation)"),
    ("time_to_success_s", "stopped at success (s)"),
    ("median_final_distance_m", "final distance (m, median)"),
    ("best_fitness", "best fitness E"),
    ("wall_s", "wall time (s)"),
    ("climb_order", "climb order (most common)"),
    ("paper_order_share", "paper's order share"),
    ("front_hind_j2_ratio", "front/hind joint-2 amplitude"),
)


def recorded_wall(run_dir: str | Path, meta: dict[str, Any] | None = None) -> float:
    """The wall seconds the training parts of the run in run_dir recorded: wall.json's
    (which the reproduction writes), else run.json's compile_s + run_s (a run that
    ``python -m quadstep.train`` made, or one never finished: 0 for what it lacks).
    meta: run.json, if already read."""
    d = Path(run_dir)
    try:
        return float(json.loads((d / WALL).read_text())["wall_s"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        pass
    meta = rundir.read_meta(d) if meta is None else meta
    return float(meta.get("compile_s", 0) or 0) + float(meta.get("run_s", 0) or 0)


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
    an = run.engine("mjx")
    starts = rollout.run_starts(run.world, run.cfg, run.seed, "heldout")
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
        row["success_native"] = float(run.engine("native").evaluate(run.best_genome, starts).success.mean())
    row.update(robust_mjx=None, robust_native=None)
    if run.cfg.success.robust_starts:
        saved = (run.summary or {}).get("robust")
        if not (saved and saved.get("starts") == run.cfg.success.robust_starts):
            saved = robust_figures(run.world, run.cfg, run.seed, run.best_genome, an)
        row.update(robust_mjx=saved["success_mjx"], robust_native=saved["success_native"])
    row["first_success_generation"] = first_success_generation(run, an, starts)
    orders = [o for o, good in zip(held.climb_orders(), ok, strict=True) if good]
    row.update(climb_order="", paper_order_share=None, front_hind_j2_ratio=None)
    if orders:
        common, _ = collections.Counter(orders).most_common(1)[0]
        row["climb_order"] = "-".join(common)
        row["paper_order_share"] = sum(o == C.PAPER_CLIMB_ORDER for o in orders) / len(orders)
        t = held.trajectory
        ratios = [plots.amplitude_ratio(t.qpos_joints[i], t.active[i]) for i in np.nonzero(ok)[0]]
        row["front_hind_j2_ratio"] = float(np.median(ratios))
    row["wall_s"] = recorded_wall(run.dir, run.meta)
    # until_success: when the run stopped (validation success), from train()'s start
    row["time_to_success_s"] = (run.summary or {}).get("until_success", {}).get("time_to_success_s")
    return Judgement(row, held)


def first_success_generation(run: Run, an: Engine, starts: Start) -> int | None:
    """The first generation whose best-so-far genome succeeds from the held-out starts.

    Walks best_history.npz (every genome that raised the best-so-far fitness) in order;
    None if none of them succeeds.
    """
    for g, genome, _ in run.history:
        if an.evaluate(genome, starts).success.mean() >= run.cfg.success.rate:
            return int(g)
    return None


def fmt(v: Any) -> str:
    """A table cell: – for None, yes/no, 3 significant figures (all the integer digits past 100)."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.2f}" if abs(v) < 10 else f"{v:.1f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def fmt_share(v: float | None) -> str:
    return "–" if v is None else f"{v:.0%}"
