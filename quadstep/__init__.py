"""quadstep: a four-legged creature learns, by evolution, to walk to a goal over a step.

CPG (Matsuoka oscillators) + ANN (7-16-16 sigmoid) + GA (evosax), simulated in
MuJoCo MJX; a whole generation is one compiled call.  Importing the package is
cheap and does not import jax, so that ``quadstep.devices`` can still configure
XLA's CPU devices first.

On Linux without a display, MUJOCO_GL defaults to ``egl`` (offscreen rendering,
Mesa's EGL on CPUs) for videos; it must be set before mujoco is imported, and
importing quadstep first does that.  An explicit MUJOCO_GL is left alone.
"""

import os as _os
import sys as _sys

if _sys.platform.startswith("linux") and not _os.environ.get("DISPLAY") and "mujoco" not in _sys.modules:
    _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
