"""Where a few fields sit inside MuJoCo's ``mjData`` struct, read off a live one.

A control callback compiled for ``mjcb_control`` receives a bare ``mjData*`` and must find
``qpos``, ``ctrl`` and the rest in it.  The struct's layout belongs to the MuJoCo release,
so rather than copy it from a header we find each field in a probe ``MjData``: an array
field is a pointer whose value the Python binding's array also holds; ``time`` is the
double we set to a value no other field has.  Each offset is checked on a second probe
(another address), so a coincidence cannot pass.
"""

from __future__ import annotations

import ctypes
from typing import NamedTuple

import mujoco
import numpy as np

ARRAYS = ("qpos", "qvel", "ctrl", "sensordata", "site_xpos", "userdata")
"""The array fields a callback reads or writes (pointers in the struct)."""

_BLOCK = 512  # bytes read at a time: the struct goes on well past the last field wanted
_LIMIT = 1 << 22  # mjData's fixed part (counters, warnings, timers, solver statistics) is ~160 kB


class Offsets(NamedTuple):
    """Byte offsets into ``mjData``: each array field's pointer, and ``time`` (a double)."""

    qpos: int
    qvel: int
    ctrl: int
    sensordata: int
    site_xpos: int
    userdata: int
    time: int


def _word(address: int) -> int:
    return int(np.frombuffer(ctypes.string_at(address, 8), np.uint64)[0])


def _find(d: mujoco.MjData) -> dict[str, int]:
    """Scan ``d``'s struct from its start, a block at a time, until every field is found;
    never far past the last one (reading beyond the struct could leave mapped memory)."""
    want = {n: np.uint64(getattr(d, n).ctypes.data) for n in ARRAYS}
    want["time"] = np.float64(d.time).view(np.uint64)
    found: dict[str, int] = {}
    words = np.zeros(0, np.uint64)
    while len(found) < len(want) and words.size * 8 < _LIMIT:
        block = ctypes.string_at(d._address + words.size * 8, _BLOCK)
        words = np.concatenate([words, np.frombuffer(block, np.uint64)])
        for name, value in want.items():
            hits = np.flatnonzero(words == value)
            if name in found or not hits.size:
                continue
            last = int(hits[0])
            # an empty field before this one shares its address: the struct declares the
            # fields in their order in the arena, so the last of a run of equal words is it
            while last + 1 < words.size and words[last + 1] == value:
                last += 1
            if last + 1 < words.size:  # the run has ended inside what was read
                found[name] = last * 8
    return found


def offsets(model: mujoco.MjModel) -> Offsets:
    """The offsets for ``model``'s data (every field in ``ARRAYS`` non-empty).

    Raises:
      RuntimeError: a field was not found, or not at the same place in a second probe:
        this MuJoCo release lays ``mjData`` out in a way this module does not handle
        (use ``rollout.native_controller="numpy"``).
    """
    empty = [n for n in ARRAYS if getattr(mujoco.MjData(model), n).size == 0]
    if empty:
        raise ValueError(f"the model's data has no {', '.join(empty)}: the threaded controller needs them")
    d = mujoco.MjData(model)
    d.time = 271828.18284  # a value no counter or pointer has
    found = _find(d)
    d2 = mujoco.MjData(model)  # another address: a coincidence cannot pass twice
    d2.time = -3.25
    ok = len(found) == len(ARRAYS) + 1 and all(
        _word(d2._address + found[n]) == getattr(d2, n).ctypes.data for n in ARRAYS
    )
    ok = ok and np.frombuffer(ctypes.string_at(d2._address + found["time"], 8), np.float64)[0] == d2.time
    if not ok:
        raise RuntimeError(
            f"could not find mjData's fields in MuJoCo {mujoco.__version__} (found {found}); "
            'use rollout.native_controller="numpy"'
        )
    off = Offsets(**found)
    return off
