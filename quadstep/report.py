"""The end of a run: the best genome re-evaluated, judged on held-out starts, plotted.

``final_evaluation`` re-runs the best genome alone from the starts of the
generation that scored it (the gap to the recorded fitness is reported, not
hidden: float32 results can shift with the batch layout, and a gait can amplify
that), then from the seed's held-out starts (success, paper Fig. 2 paths,
Fig. 3 joint angles), and returns the summary that becomes summary.json.
"""

from __future__ import annotations

from pathlib import Path


def final_evaluation(
    world, cfg, seed, best, best_fit, best_gen, out: Path, plots: bool, metrics, video: bool = False
) -> dict:
    """Re-evaluate the best genome, judge it on held-out starts, draw the plots; with
    ``video``, film it from the first held-out start it succeeds from (best.mp4)."""
    import jax.numpy as jnp
    import numpy as np

    from quadstep import analysis, rollout
    from quadstep import plots as plots_mod
    from quadstep import success as success_mod

    an = analysis.Analyser(world, cfg)
    own = an.evaluate(best, an.training_starts(seed, best_gen))
    re_fit = float(rollout.aggregate(cfg, jnp.asarray(own.summary.fitness)[None])[0])
    held = an.evaluate(best, an.heldout_starts(seed))
    ok = held.success
    orders = ["-".join(success_mod.climb_order(held.trajectory.contact_step[i])) for i in range(len(ok))]
    summary = {
        "best_fitness": best_fit,
        "best_generation": best_gen,
        "start_distance": world.start_distance,
        "reevaluation": {
            "fitness": re_fit,
            "gap": re_fit - best_fit,
            "note": "the best genome re-run alone from its generation's starts; a gap is float32 "
            "batch-layout noise amplified by the gait's sensitivity",
        },
        "heldout": {
            "starts": int(len(ok)),
            "successes": int(ok.sum()),
            "success_rate": float(ok.mean()),
            "succeeded": bool(ok.mean() >= cfg.success.rate),
            "median_final_distance": float(np.median(held.summary.final_distance)),
            "mean_fitness": float(held.summary.fitness.mean()),
            "fallen": int(held.summary.fallen.sum()),
            "unstable": int(held.summary.unstable.sum()),
            "median_steps_to_goal": (
                float(np.median(held.summary.steps_to_goal[held.summary.reached]))
                if held.summary.reached.any()
                else None
            ),
            "climb_orders": orders,
            "front_hind_j2_ratio": plots_mod.amplitude_ratio(
                held.trajectory.qpos_joints[0], held.trajectory.active[0]
            ),
        },
    }
    pick = int(np.argmax(ok)) if ok.any() else 0
    if plots and metrics:
        plots_mod.fitness_curve(metrics, out / "fitness.png")
        plots_mod.fitness_spread(metrics, out / "fitness_spread.png")
        plots_mod.path_top_view(
            world,
            held.trajectory.pos,
            held.trajectory.active,
            out / "path.png",
            title=f"Best individual from {len(ok)} held-out starts: {int(ok.sum())} succeed",
        )
        plots_mod.joint2_angles(
            held.trajectory.qpos_joints[pick],
            held.trajectory.active[pick],
            out / "joint2.png",
            world.cfg.timestep,
        )
    if video:
        summary["video"] = best_video(world, cfg, held, pick, out / "best.mp4")
    return summary


def best_video(world, cfg, evaluation, i: int, path: Path) -> dict:
    """Film episode i of an Evaluation to path; what was written, or why not (never raises
    for a missing OpenGL context: a finished run is not lost to its video)."""
    import time

    import jax

    from quadstep import video as video_mod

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
    except (video_mod.VideoError, ValueError, OSError) as e:
        return {"error": f"no video: {e}"}
    return {"file": path.name, "heldout_start": i, "render_s": round(time.perf_counter() - t0, 1)}
