"""Warm starts: a new run that begins from another run's last population, or its champion.

``read(source, cfg, population_based)`` gives what the new run's generation 0 is made of
(``evolve.generation.Evolver.init``):

- a population-based strategy (our GAs) starts from the source's last population when the
  source's newest checkpoint holds one of this run's size, else from the source's champion
  and ``ga.population - 1`` copies of it mutated by ``ga.mutation_std``;
- a distribution-based strategy (an ES) starts with its mean at the source's mean, where
  the source's strategy has one, else at its champion.

The source may be any run, finished or not, of any world and config whose network is this
run's (``ann``'s layout: the same genome).  What was taken is recorded in run.json
(``init_from``) and kept in the run directory (``init.npz``), so that a resume, or a source
that later changes, makes the same run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from quadstep.errors import CheckpointError, RunError
from quadstep.runs import checkpoint, rundir


class Init(NamedTuple):
    """genomes: (P, G) a population, or (G,) one genome (a champion, or an ES's mean), float32.
    record: run.json's ``init_from`` (the source, what was taken, from which generation)."""

    genomes: np.ndarray
    record: dict[str, Any]


def _network(cfg: Any) -> tuple[int, int, str]:
    """What gives a genome its layout (a warm start needs the source's to be this run's):
    the weights, the hidden units, the optional inputs."""
    return cfg.ann.n_genes, cfg.ann.hidden, cfg.ann.inputs


def _show(net: tuple[int, int, str]) -> str:
    return f"{net[0]} weights, ann.hidden={net[1]}, ann.inputs={net[2]!r}"


def read(source: Any, cfg: Any, population_based: bool) -> Init:
    """What a run of ``cfg`` begins from when warm-started from the run in ``source`` (a run
    directory, or a ``Run``).  RunError if source holds no run, or its network differs."""
    source = getattr(source, "dir", source)
    if isinstance(source, bytes) or not isinstance(source, str | Path):
        raise RunError(f"init_from={source!r}: give a run directory (a path) or a quadstep Run")
    source = Path(source)
    saved = rundir.open_run(source)
    mine, theirs = _network(cfg), _network(saved.cfg)
    if mine != theirs:
        raise RunError(
            f"init_from={source}: its network ({_show(theirs)}) is not this run's ({_show(mine)}); a warm "
            "start needs the same genome: set those fields as the source has them"
        )
    n = cfg.ann.n_genes
    arrays, generation = _newest(source)
    if population_based:
        pop = arrays.get("state.strategy.population")
        if pop is not None and pop.shape == (cfg.ga.population, n):
            return _init(pop, source, "population", generation)
    else:
        mean = arrays.get("state.strategy.mean")
        if mean is not None and mean.shape == (n,):
            return _init(mean, source, "mean", generation)
    best = rundir.read_best(source, n)
    if best is not None:
        return _init(best.genome, source, "champion", best.generation)
    if "state.best_genome" in arrays:
        return _init(arrays["state.best_genome"], source, "best so far", generation)
    raise RunError(
        f"init_from={source}: the run has no champion and no checkpoint yet; let it run a block first"
    )


def _newest(source: Path) -> tuple[dict[str, np.ndarray], int | None]:
    """The arrays of the source's newest readable checkpoint (none: {}), and its generation."""
    for _, path in checkpoint.listing(source):
        try:
            arrays, meta = checkpoint.read(path)
        except CheckpointError:
            continue
        return arrays, meta.get("generation")
    return {}, None


def _init(genomes: np.ndarray, source: Path, what: str, generation: int | None) -> Init:
    g = rundir.finite_genome(np.asarray(genomes), f"init_from={source}")
    return Init(g, {"run": str(source), "from": what, "generation": generation})
