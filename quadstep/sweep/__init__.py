"""``quadstep.sweep``: many training runs as one compiled program.

``sweep(cfgs, seeds, outs)`` trains R runs that differ in their seeds (and, with the
default GA or the elitist GA, in ``ga.mutation_std`` and ``ga.crossover_rate``) as one vmapped program
(runs x population x starts), each with its own run directory, the one ``quadstep.train``
would write for it; ``resume=True`` continues them all.  The command line is
``python -m quadstep.sweep`` (``quadstep/sweep/__main__.py``).  What is shared and what is
each run's: ``quadstep.runs.sweeping``; the compiled block: ``quadstep.core.sweep``.

Example::

    from quadstep.sweep import sweep
    runs = sweep(cfg, seeds=range(10), outs="runs/sweep")   # runs/sweep/seed0 ... seed9

Lazy, as ``quadstep`` is: importing this module imports no jax (the command line sets the
CPU device count first).
"""

from typing import Any

__all__ = ["SweepInterrupted", "sweep"]


def __getattr__(name: str) -> Any:
    if name not in __all__:
        raise AttributeError(f"module 'quadstep.sweep' has no attribute {name!r}")
    from quadstep.runs import sweeping

    return getattr(sweeping, name)
