"""The versions a run's numbers depend on: recorded with every run, checked on resume."""

from __future__ import annotations

import functools
import platform
from importlib.metadata import PackageNotFoundError, version

from quadstep import __version__

CHECKED = ("quadstep", "jax", "jaxlib", "mujoco", "mujoco-core", "mujoco-mjx", "evosax", "numba")
"""Package versions that must match for a resumed run to continue bit for bit (those a
checkpoint recorded: one written before a key was recorded is not checked on it)."""


@functools.cache
def versions() -> dict[str, str]:
    """The versions of quadstep, Python and the packages a run's numbers depend on (``CHECKED``,
    and numpy, recorded but not checked; "absent" for one not installed: mujoco-core provides
    ``import mujoco`` where the mujoco distribution is not installed)."""
    out = {"quadstep": __version__, "python": platform.python_version()}
    for pkg in (*(k for k in CHECKED if k != "quadstep"), "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "absent"
    return dict(out)
