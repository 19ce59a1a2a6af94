"""The end of a run: the champion chosen, re-evaluated, judged on held-out starts, plotted.

``choose_champion`` picks best.npz's genome on validation starts; ``final_evaluation`` re-runs the best genome alone from the starts of the
generation that scored it (the gap to the recorded fitness is reported, not
hidden: float32 results can shift with the batch layout, and a gait can amplify
that), then from the seed's held-out starts (success, paper Fig. 2 paths,
Fig. 3 joint angles), and returns the summary that becomes summary.json.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from quadstep.runs import rundir, until_success

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.engines.base import Evaluation
    from quadstep.engines.mjx import MJXEngine
    from quadstep.evolve.generation import EvolveState


def choose_champion(
    an: MJXEngine, cfg: Config, seed: int, state: EvolveState, history: rundir.History = ()
) -> dict[str, Any]:
    """The genome best.npz holds: of the best-so-far genome, every earlier genome that
    raised the best so far (``history``: (generation, genome, fitness) entries, as
    best_history.npz holds them) and the last generation's best
    ``ga.champion_candidates``, the one that succeeds from the most of
    ``ga.champion_starts`` validation starts (``Keys.validation``: neither training's
    nor the held-out judgement's), ties broken by its mean fitness from them; a candidate
    that also reaches ``ga.stop_rate`` from the ``ga.confirm_starts`` confirmation starts
    (run only for those that reach it from the validation starts) comes before any that
    does not, so a run that stopped at success is judged with a genome that stopped it.

    Training fitness comes from a few starts and its top is a winner's curse (a
    chaotic gait that was lucky on them), and a later record can be a worse gait
    than an earlier one; the validation starts measure what
    the held-out judgement will, without touching its starts.

    Returns a dict: best (a ``rundir.Best``: genome (G,), its training fitness and
    generation, validation_fitness), and the figures of the choice (JSON-able).
    """
    import jax.numpy as jnp
    import numpy as np

    from quadstep.evolve import generation as evolve
    from quadstep.model import rollout

    genomes, fits, gens = evolve.champion_candidates(state, cfg.ga.champion_candidates)
    means = set(np.flatnonzero(np.isnan(fits)).tolist())
    for i in means:  # an ES's mean: scored (in MJX) from its generation's starts
        starts = evolve.run_starts(an.world, cfg, seed, "training", int(gens[i]))
        per_start = an.evaluate(genomes[i], starts).summary.fitness
        fits[i] = float(rollout.aggregate(cfg, jnp.asarray(per_start)[None])[0])
    n_last = len(genomes)
    # newest first: a record broken later was scored higher, and ties go to the first
    earlier = [h for h in reversed(list(history)) if not any(np.array_equal(h[1], g) for g in genomes)]
    if earlier:
        genomes = np.concatenate([genomes, np.stack([np.asarray(h[1], genomes.dtype) for h in earlier])])
        fits = np.concatenate([fits, np.array([h[2] for h in earlier], fits.dtype)])
        gens = np.concatenate([gens, np.array([h[0] for h in earlier], gens.dtype)])
    if cfg.ga.champion_starts < 1 or len(genomes) == 1:
        best = rundir.Best(genomes[0], float(fits[0]), int(gens[0]), float("nan"))
        return {**_figures(best), "best": best, "chosen_from": "best so far (no validation)"}
    starts = evolve.run_starts(an.world, cfg, seed, "validation")
    evs = [an.evaluate(g, starts) for g in genomes]
    val = np.array([float(np.mean(ev.summary.fitness)) for ev in evs])
    ok = np.array([float(np.mean(ev.success)) for ev in evs])
    conf = _confirmation(an, cfg, seed, genomes, ok)
    confirmed = until_success.reached(cfg, conf).astype(int)  # the stop's own test (NaN: not run)
    i = int(np.lexsort((-val, -ok, -confirmed))[0])
    best = rundir.Best(genomes[i], float(fits[i]), int(gens[i]), float(val[i]))
    return {
        **_figures(best),
        "best": best,
        "validation_success": float(ok[i]),
        "confirmation_success": float(conf[i]),
        "chosen_from": "best so far"
        if i == 0
        else "the strategy's mean"
        if i in means
        else (
            f"last generation's rank {i}" if i < n_last else f"the best so far at generation {int(gens[i])}"
        ),
        "candidates": [
            {
                "training_fitness": float(f),
                "generation": int(g),
                "validation_fitness": float(v),
                "validation_success": float(o),
                "confirmation_success": float(c),
            }
            for f, g, v, o, c in zip(fits, gens, val, ok, conf, strict=True)
        ],
    }


def _confirmation(an: MJXEngine, cfg: Config, seed: int, genomes: Any, ok: Any) -> Any:
    """(C,) success from the ``ga.confirm_starts`` confirmation starts of each candidate
    whose validation success ``ok`` (C,) reached ``ga.stop_rate`` (NaN for the rest, and
    for all without confirmation starts): the choice prefers one that passes both, as the
    stop at success does (``quadstep.runs.until_success``)."""
    import numpy as np

    from quadstep.evolve import generation as evolve

    conf = np.full(len(genomes), np.nan)
    passed = np.flatnonzero(until_success.reached(cfg, ok)) if cfg.ga.confirm_starts else []
    if len(passed):
        starts = evolve.run_starts(an.world, cfg, seed, "confirmation")
        for j in passed:
            conf[j] = float(np.mean(an.evaluate(genomes[j], starts).success))
    return conf


def _figures(best: rundir.Best) -> dict[str, Any]:
    return {
        "fitness": best.fitness,
        "generation": best.generation,
        "validation_fitness": best.validation_fitness,
    }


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
    from the first held-out start it succeeds from (best.mp4).

    Returns the dict that becomes summary.json.
    """
    import jax.numpy as jnp
    import numpy as np

    from quadstep import engines
    from quadstep.evolve import generation as evolve
    from quadstep.model import rollout

    world, cfg = an.world, an.cfg
    starts = evolve.run_starts(world, cfg, seed, "training", best.generation)
    if engine == "native":
        own_fitness = (
            engines.make(world, cfg, 1, cfg.rollout.n_starts, name="native")
            .evaluate(best.genome, starts)
            .summary.fitness
        )
    else:
        own_fitness = an.evaluate(best.genome, starts).summary.fitness
    re_fit = float(rollout.aggregate(cfg, jnp.asarray(own_fitness)[None])[0])
    held = an.evaluate(best.genome, evolve.run_starts(world, cfg, seed, "heldout"))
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
    import numpy as np

    from quadstep.viz import plots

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


def _plots(an: MJXEngine, held: Evaluation, pick: int, metrics: Sequence[dict], out: Path) -> None:
    """fitness.png, fitness_spread.png, path.png (every held-out start), joint2.png (start ``pick``)."""
    from quadstep.viz import plots

    world, cfg, ok, t = an.world, an.cfg, held.success, held.trajectory
    plots.fitness_curve(metrics, out / "fitness.png", cfg.rollout.aggregate)
    plots.fitness_spread(metrics, out / "fitness_spread.png", cfg.rollout.aggregate)
    title = f"Best individual from {len(ok)} held-out starts: {int(ok.sum())} succeed"
    plots.path_top_view(world, t.pos, t.active, out / "path.png", title=title)
    plots.joint2_angles(t.qpos_joints[pick], t.active[pick], out / "joint2.png", world.cfg.timestep)


def best_video(an: MJXEngine, evaluation: Evaluation, i: int, path: Path) -> dict[str, Any]:
    """Film episode i of an Evaluation to path; what was written, or why not (never raises
    for a missing OpenGL context: a finished run is not lost to its video)."""
    import time

    import jax

    from quadstep.viz import video as video_mod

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
    except (video_mod.VideoError, ValueError, OSError) as e:
        return {"error": f"no video: {e}"}
    return {"file": path.name, "heldout_start": i, "render_s": round(time.perf_counter() - t0, 1)}
