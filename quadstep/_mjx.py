"""``mujoco.mjx``, imported quietly.

MJX tries to import NVIDIA Warp at import time and prints "Failed to import
warp" when it is absent, which it is on CPU machines, where it is harmless.
Everything in quadstep imports mjx from here so that users never see it.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["make_data", "mjx", "put_model"]


def put_model(m):
    """``mjx.put_model`` on this process's first device: MJX's default, ``jax.devices()[0]``,
    is process 0's device in a multi-process run, which no other process can address."""
    import jax

    return mjx.put_model(m, device=jax.local_devices()[0])


def make_data(m):
    """``mjx.make_data`` on this process's first device (as ``put_model``)."""
    import jax

    return mjx.make_data(m, device=jax.local_devices()[0])
