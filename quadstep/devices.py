"""Spreading the population over every local device with jax.sharding.

On CPU, XLA sees one device unless told otherwise; ``configure_host_devices``
sets ``--xla_force_host_platform_device_count`` to the core count, and must run
before jax is imported (``python -m quadstep.train`` does so first thing).  On
a GPU machine the GPUs are the devices and nothing needs setting.

It also turns off XLA's YNNPACK fusions on CPU
(``--xla_cpu_experimental_ynn_fusion_type=``): with them, an MJX episode loop run
on two or more CPU devices at once kept every step's buffers until the loop
ended, 22 GB for 512 episodes of 1500 steps against 1 GB without them, and it
ran slower too (see docs/performance.md).

The batch of episodes (population x starts) is split along its leading axis;
model and genomes are replicated.  MJX needs Auto axis types (jax 0.12's
make_mesh defaults to Explicit, and MJX then raises ShardingTypeError).
"""

from __future__ import annotations

import os
import platform
import resource
import sys
import warnings
from pathlib import Path
from typing import Any

from quadstep import atomic, distributed
from quadstep.errors import DeviceError


def cpu_count() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def memory_bytes() -> int:
    """The memory this process may use (bytes): the machine's, or less where a cgroup's
    ``memory.max`` or an address-space limit (``ulimit -v``) says so."""
    limits = [os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")]
    try:
        text = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if text.isdigit():
            limits.append(int(text))
    except OSError:  # no cgroup v2 here
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        limits.append(soft)
    return min(limits)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; the platform's name where there is none):
    timings of different models do not compare, so runs and benchmarks record it."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


NO_YNN_FUSION = "--xla_cpu_experimental_ynn_fusion_type="


def xla_flags(n: int | None = None, flags: str = "") -> str:
    """flags plus one CPU device per core (or n) and no YNNPACK fusions, unless flags set them."""
    out = flags.split()
    if not any("xla_force_host_platform_device_count" in f for f in out):
        out.append(f"--xla_force_host_platform_device_count={n or cpu_count()}")
    if not any("xla_cpu_experimental_ynn_fusion_type" in f for f in out):
        out.append(NO_YNN_FUSION)
    return " ".join(out)


def configure_host_devices(n: int | None = None) -> None:
    """Set XLA_FLAGS for n CPU devices (default: one per core) and no YNNPACK
    fusions (see the module docstring), keeping whatever XLA_FLAGS already sets.

    Raises DeviceError if jax was already imported: the flags would be ignored.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = xla_flags(n, flags)
    if wanted == flags:
        return
    if "jax" in sys.modules:
        raise DeviceError(
            "configure_devices() must run before jax is imported (restart the kernel or process and "
            "call it first), or set "
            f"XLA_FLAGS='{xla_flags(n)}' in the environment instead"
        )
    os.environ["XLA_FLAGS"] = wanted


def batch_shardings(n_devices: int | None = None) -> tuple[Any, Any]:
    """(batch, replicated) NamedShardings over the first n devices of this process (of every
    process, in a multi-process run: ``quadstep.distributed``), or (None, None) when that is
    one device (nothing to split)."""
    import jax
    from jax.sharding import AxisType, NamedSharding, PartitionSpec

    per_process = [jax.local_devices(process_index=p) for p in range(jax.process_count())]
    n = min(n_devices or len(per_process[0]), *(len(d) for d in per_process))
    devs = [d for local in per_process for d in local[:n]]
    if len(devs) <= 1:
        return None, None
    mesh = jax.make_mesh((len(devs),), ("batch",), axis_types=(AxisType.Auto,), devices=devs)
    return NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())


def enable_compilation_cache(path: str | Path | None = None) -> None:
    """JAX's persistent compilation cache in ``path`` (default ``default_cache_dir()``; ''
    turns it off), so a second run of the same shapes loads its compiled code instead of
    compiling it again."""
    import jax

    global _CACHE_OFF
    default = path is None
    path = default_cache_dir() if default else str(path)
    _CACHE_OFF = not path
    if not path:
        return

    if distributed.process_count() > 1:  # not jax.process_count(): it would start the backend
        # a multi-process run compiles afresh: with executables loaded from the cache (even
        # each process's own) the first collective hung (jax 0.12, gloo, native engine)
        return

    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        atomic.check_can_write(Path(path))
    except OSError as e:
        if default:  # a read-only home: run without the cache rather than not at all
            _CACHE_OFF = True
            warnings.warn(
                f"the compilation cache's default directory {path} cannot be written ({e.strerror or e}): "
                "compiling without a cache (set QUADSTEP_CACHE_DIR or --cache-dir to keep one)",
                stacklevel=2,
            )
            return
        raise DeviceError(
            f"cache_dir={path}: cannot be used for the compilation cache ({e.strerror or e}); "
            "choose another, or cache_dir='' to compile without it"
        ) from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    # 0.1 s: the small start-up functions too (generation 0's init), which a warm start loads
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


_CACHE_OFF = False


def compilation_cache_off() -> bool:
    """Whether ``enable_compilation_cache`` turned every disk cache off (``cache_dir=''``, or a
    default directory that cannot be written): the native engine then compiles in memory too."""
    return _CACHE_OFF


def default_cache_dir() -> str:
    """$QUADSTEP_CACHE_DIR, or $XDG_CACHE_HOME/quadstep/jax ($XDG_CACHE_HOME defaults to ~/.cache)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return os.environ.get("QUADSTEP_CACHE_DIR", str(Path(base) / "quadstep" / "jax"))
