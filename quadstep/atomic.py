"""Files written atomically: a reader, or a kill at any instant, sees the old file or the new one.

The data goes to a temporary file in the same directory (``.NAME.tmp-PID``),
which is flushed and fsynced, then renamed over the target, then the directory
is fsynced.  ``remove_temporaries`` clears what a killed writer left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def temporary(path: Path, keep_suffix: bool = False) -> Path:
    """The temporary file beside ``path`` that a write goes to first: ``.NAME.tmp-PID`` (with
    ``keep_suffix``, ``.STEM.tmp-PID.SUFFIX``, for writers that choose a format by it)."""
    if keep_suffix:
        return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def is_temporary(name: str) -> bool:
    """A file name that ``temporary`` makes: what a killed writer leaves behind."""
    return name.startswith(".") and ".tmp-" in name


def check_can_write(directory: Path) -> None:
    """Raise OSError unless this process can create a file in ``directory`` (tried, then
    removed: permission bits alone do not say it, e.g. as root or on a read-only mount)."""
    probe = directory / f".quadstep-probe-{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """Write ``path`` via ``write(fh)`` into a temporary file, fsync it, rename it over path.

    The temporary file is removed if ``write`` raises (or the process is interrupted).
    """
    path = Path(path)
    tmp = temporary(path)
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write bytes to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 text to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented strict JSON (and a final newline) to ``path`` atomically;
    ValueError for a NaN or infinity, which JSON cannot hold."""
    return atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def remove_temporaries(*dirs: str | Path) -> list[Path]:
    """Delete the temporary files that a killed writer left in these directories."""
    removed = []
    for d in map(Path, dirs):
        for p in [p for p in d.iterdir() if is_temporary(p.name)] if d.is_dir() else []:
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(p)
    return removed
