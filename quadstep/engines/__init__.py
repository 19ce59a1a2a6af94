"""The engines that run the model's episodes: MJX, and native MuJoCo with the model's step
compiled into its threads.

``make`` builds the engine a config names (``rollout.engine``; ``base.resolve``: "auto"
is native on a CPU, MJX elsewhere) for a batch of P genomes x K starts; every engine's
``run(genomes, starts)`` returns an ``Evaluation`` (``base``).  ``generation`` gives the
traced evaluate a compiled generation calls (``quadstep.evolve``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from quadstep import devices, distributed
from quadstep.engines import mjx, native
from quadstep.engines.base import NAMES, Engine, Evaluation, resolve

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.model.world import World

__all__ = ["NAMES", "Engine", "Evaluation", "generation", "make", "resolve"]


def make(
    world: World, cfg: Config, population: int = 1, starts: int | None = None, *, name: str | None = None,
    record: bool = False, nthread: int = 0,
) -> Engine:  # fmt: skip
    """The engine ``name`` (default: ``cfg.rollout.engine``) for ``population`` genomes x
    ``starts`` starts (default: the most any of a run's start sets has); ``record``: the
    episodes' trajectories too; ``nthread``: the native batch's threads (0: every CPU)."""
    name = resolve(cfg.rollout.engine if name is None else name)
    starts = starts or mjx.default_starts(cfg)
    if name == "mjx":
        return mjx.MJXEngine(world, cfg, population, starts, record=record)
    if name == "native":
        return native.NativeEngine(world, cfg, population, starts, record=record, nthread=nthread)
    raise ValueError(f"engine {name!r}: choose one of {', '.join(NAMES)}")


def generation(
    world: World, cfg: Config, name: str, sharding: Any = None, runs: int | None = None
) -> tuple[Any, Engine | None]:
    """(evaluate(mx, genomes (P, G), starts (K, ...)[, go]) -> Summary (P, K), the native
    engine behind it or None) for a compiled generation of ``cfg.ga.population`` genomes
    from ``rollout.n_starts`` starts on engine ``name`` ("mjx" or "native").

    sharding: MJX splits the episodes over its devices; natively each process runs its share
    of the population on its own cores.  runs: the generation is vmapped over a sweep's R
    runs (natively, each run's episodes in turn in one run's batch)."""
    if name == "mjx":
        return mjx.make_evaluate(world, cfg, sharding), None
    n = 1 if sharding is None else sharding.mesh.size
    threads = (
        0
        if distributed.process_count() == 1
        else max(1, devices.cpu_count() // distributed.local_processes())
    )
    engine = native.NativeEngine(world, cfg, cfg.ga.population // n, cfg.rollout.n_starts, nthread=threads)
    return native.shard(native.traced(engine, runs), sharding), engine
