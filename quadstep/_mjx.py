"""``mujoco.mjx``, imported quietly.

MJX tries to import NVIDIA Warp at import time and prints "Failed to import
warp" when it is absent, which it is on CPU machines, where it is harmless.
Everything in quadstep imports mjx from here so that users never see it.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
