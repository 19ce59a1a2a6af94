"""A run directory as a Python object: ``load(run_dir)`` -> ``Run``.

``Run`` reads what ``quadstep.train`` wrote (``quadstep.runs.rundir``): the
config, seed, run.json, metrics, the champion genome, the final summary; any
finished or interrupted run loads (what it has not written yet is None or
empty).  ``run.episode(...)`` runs its genome for one recorded episode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from quadstep import config as config_mod
from quadstep import engines
from quadstep.errors import ConfigError, RunError, WorldError
from quadstep.model import world as world_mod
from quadstep.runs import judgement, rundir
from quadstep.runs.episode import Episode, run_episode, starts_of

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.engines.base import Engine, Evaluation
    from quadstep.model.world import World


@dataclass(frozen=True)
class Run:
    """A training run, loaded from its directory.

    Attributes:
      dir: the run directory.
      cfg: its config (config.json, with any overrides given to ``load``).
      seed: its seed.  meta: run.json (versions, devices, timings; "finished" once complete).
    """

    dir: Path
    cfg: Config
    seed: int
    meta: dict[str, Any] = field(repr=False)

    @property
    def finished(self) -> bool:
        """The run completed (its final judgement is in summary.json)."""
        return bool(self.meta.get("finished"))

    @cached_property
    def world(self) -> World:
        """The compiled MuJoCo world of the run's config."""
        return world_mod.load(self.cfg.world)

    @property
    def dt(self) -> float:
        """Seconds per control step (world.timestep)."""
        return float(self.cfg.world.timestep)

    @cached_property
    def metrics(self) -> list[dict[str, int | float]]:
        """metrics.csv: one dict per generation (``rundir.METRIC_FIELDS``; fitness is E, eq 9,
        aggregated over each genome's starts by ``rollout.aggregate``); [] before the first."""
        return rundir.read_metrics(self.dir)

    @cached_property
    def best(self) -> rundir.Best | None:
        """best.npz: the champion (genome (G,), training fitness E, generation, validation
        fitness); None until the run has finished."""
        return rundir.read_best(self.dir, self.cfg.ann.n_genes)

    @property
    def best_genome(self) -> np.ndarray | None:
        """The champion's genome, (G,) float32 (G = ``ann.n_genes``, 400 by default), or None."""
        return None if self.best is None else self.best.genome

    @cached_property
    def summary(self) -> dict[str, Any] | None:
        """summary.json: the champion judged on held-out starts ("heldout": successes, starts,
        success_rate, median_final_distance (m), ...), its re-evaluation, the champion choice
        and the run's timings; None until the run has finished."""
        return rundir.read_summary(self.dir)

    @cached_property
    def history(self) -> rundir.History:
        """best_history.npz: (generation, genome (G,), fitness) of every best-so-far record."""
        return rundir.read_history(self.dir)

    @cached_property
    def _engines(self) -> dict[str, Engine]:
        return {}

    def engine(self, name: str = "mjx") -> Engine:
        """The engine ``name`` ("mjx" or "native") recording one genome of this run's config
        from up to as many starts as any of its start sets has (built once per Run; MJX's
        compiles at the first episode, or loads from the compilation cache)."""
        if name not in engines.NAMES:
            raise RunError(f"engine={name!r}: choose one of {', '.join(engines.NAMES)}")
        if name not in self._engines:
            self._engines[name] = engines.make(self.world, self.cfg, name=name, record=True)
        return self._engines[name]

    def with_config(self, cfg: Config) -> Run:
        """The same run directory seen with another config (e.g. a longer episode)."""
        return dataclasses.replace(self, cfg=cfg)

    def genome_of(self, genome: str | Path | np.ndarray | None = None) -> tuple[np.ndarray, str]:
        """(genome (G,) float32, where it came from): the champion by default, or a genome
        file (.npz with "genome", or .npy), or an array.  RunError if there is none."""
        n = self.cfg.ann.n_genes
        if genome is None:
            if self.best is None:
                raise RunError(
                    f"{self.dir}: no {rundir.BEST} yet (the run has not finished; resume it with "
                    f"resume={self.dir}), or pass genome="
                )
            return self.best.genome, str(self.dir / rundir.BEST)
        if isinstance(genome, str | Path):
            return rundir.read_genome(genome, n), str(genome)
        if not isinstance(genome, np.ndarray | list | tuple) and not hasattr(genome, "__array__"):
            raise RunError(f"genome={genome!r}: give a genome file (.npz or .npy) or an array of {n} floats")
        g = np.asarray(genome)
        if (
            g.shape != (n,)
            or not np.issubdtype(g.dtype, np.number)
            or np.issubdtype(g.dtype, np.complexfloating)
        ):
            raise RunError(f"genome: an array of {n} finite floats, not {g.shape} {g.dtype}")
        return rundir.finite_genome(g, "genome"), "array"

    def heldout(self, engine: str = "mjx", genome: str | Path | np.ndarray | None = None) -> Evaluation:
        """The champion (or ``genome``) from every held-out start of the seed
        (``success.heldout_starts``, a key training never used), recorded: an ``Evaluation``
        with summary fields (n,), trajectory fields (n, T, ...) and ``success`` (n,)."""
        eng = self.engine(engine)
        g, _ = self.genome_of(genome)
        return eng.evaluate(g, starts_of(self, "heldout"))

    def judge(self, native: bool = True) -> judgement.Judgement:
        """Judge the finished run as the paper's reproduction does (``judgement.judge``):
        success from the held-out starts in MJX (and native MuJoCo), the first successful
        generation, the climbing order, the front/hind joint-2 ratio."""
        if not isinstance(native, bool | np.bool_):
            raise RunError(f"native={native!r}: give True (judge in native MuJoCo too) or False")
        return judgement.judge(self, bool(native))

    def episode(
        self,
        start: int = 0,
        *,
        starts: str = "heldout",
        engine: str = "mjx",
        seconds: float | None = None,
        genome: str | Path | np.ndarray | None = None,
    ) -> Episode:
        """Run the champion (or ``genome``) for one recorded episode.

        Args:
          start: index into ``starts``: "heldout" (the seed's ``success.heldout_starts``
            starts, never used in training) or "training" (the generation's own that
            scored the champion).
          engine: "mjx" (as in training) or "native" (MuJoCo's C engine, float64).
          seconds: episode length (default ``rollout.episode_seconds``).
          genome: a genome file or array (G,) instead of the champion.
        """
        return run_episode(self, start, starts=starts, engine=engine, seconds=seconds, genome=genome)


def load(run_dir: str | Path, overrides: Iterable[str] = ()) -> Run:
    """The run in ``run_dir`` (finished or not); ``overrides``: 'section.field=value' strings
    applied to its config (e.g. ``["video.width=1280"]``).

    Raises RunError if the directory holds no run, ConfigError or WorldError if its
    config (with the overrides) cannot make a world.
    """
    saved = rundir.open_run(run_dir, overrides)
    config_mod.validate(saved.cfg)
    run = Run(saved.dir, saved.cfg, saved.seed, saved.meta)
    try:
        run.cfg.video.check(run.world.model)
    except WorldError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return run
