"""Spreading the population over every local device with jax.sharding.

On CPU, XLA sees one device unless told otherwise; ``configure_host_devices``
sets ``--xla_force_host_platform_device_count`` to the core count, and must run
before jax is imported (``python -m quadstep.train`` does so first thing).  On
a GPU machine the GPUs are the devices and nothing needs setting.

The batch of episodes (population x starts) is split along its leading axis;
model and genomes are replicated.  MJX needs Auto axis types (jax 0.12's
make_mesh defaults to Explicit, and MJX then raises ShardingTypeError).
"""

from __future__ import annotations

import os
import sys


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def configure_host_devices(n: int | None = None) -> None:
    """Ask XLA for n CPU devices (default: one per core) unless XLA_FLAGS sets it.

    Raises RuntimeError if jax was already imported: the flag would be ignored.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    if "jax" in sys.modules:
        raise RuntimeError(
            "configure_host_devices() must run before jax is imported; "
            "set XLA_FLAGS=--xla_force_host_platform_device_count=N yourself instead"
        )
    n = n or cpu_count()
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def batch_shardings(n_devices: int | None = None):
    """(batch, replicated) NamedShardings over the first n local devices, or
    (None, None) when there is one device (nothing to split)."""
    import jax
    from jax.sharding import AxisType, NamedSharding, PartitionSpec

    devs = jax.local_devices()
    n = min(n_devices or len(devs), len(devs))
    if n <= 1:
        return None, None
    mesh = jax.make_mesh((n,), ("batch",), axis_types=(AxisType.Auto,), devices=devs[:n])
    return NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
