"""The champion: the genome best.npz holds, chosen on validation starts.

Training fitness comes from a few starts and its top is a winner's curse (a chaotic gait
that was lucky on them), and a later record can be a worse gait than an earlier one; the
validation starts (``Keys.validation``: neither training's nor the held-out judgement's)
measure what the held-out judgement will, without touching its starts.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax.numpy as jnp
import numpy as np

from quadstep.evolve import generation as evolve
from quadstep.model import rollout
from quadstep.runs import rundir, until_success

if TYPE_CHECKING:
    from quadstep.config import Config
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
    genomes, fits, gens = evolve.champion_candidates(state, cfg.ga.champion_candidates)
    means = set(np.flatnonzero(np.isnan(fits)).tolist())
    for i in means:  # an ES's mean: scored (in MJX) from its generation's starts
        starts = rollout.run_starts(an.world, cfg, seed, "training", int(gens[i]))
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
    starts = rollout.run_starts(an.world, cfg, seed, "validation")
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
    conf = np.full(len(genomes), np.nan)
    passed = np.flatnonzero(until_success.reached(cfg, ok)) if cfg.ga.confirm_starts else []
    if len(passed):
        starts = rollout.run_starts(an.world, cfg, seed, "confirmation")
        for j in passed:
            conf[j] = float(np.mean(an.evaluate(genomes[j], starts).success))
    return conf


def _figures(best: rundir.Best) -> dict[str, Any]:
    return {
        "fitness": best.fitness,
        "generation": best.generation,
        "validation_fitness": best.validation_fitness,
    }
