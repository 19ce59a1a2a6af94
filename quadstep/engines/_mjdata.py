"""Where a few fields sit inside MuJoCo's ``mjData`` and ``mjContact`` structs, read off live ones.

A control callback compiled for ``mjcb_control`` receives a bare ``mjData*`` and must find
``qpos``, ``ctrl``, the contacts and the rest in it.  The structs' layout belongs to the
MuJoCo release, so rather than copy it from a header we find each field in a probe
``MjData``: an array field is a pointer whose value the Python binding's array also holds;
``time`` and ``ncon`` are a double and an int we set to values no other field has.  Each
offset is checked on a second probe (another address), so a coincidence cannot pass.  An
``mjContact``'s fields are read off the binding's views of a probe's contacts (their
addresses and stride).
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
_NCON = 1234567  # a contact count no other int field holds


class Offsets(NamedTuple):
    """Byte offsets into ``mjData``: each array field's pointer, ``time`` (a double), ``ncon``
    (an int) and ``contact`` (the pointer to the contacts)."""

    qpos: int
    qvel: int
    ctrl: int
    sensordata: int
    site_xpos: int
    userdata: int
    time: int
    ncon: int
    contact: int


class ContactLayout(NamedTuple):
    """Byte offsets inside one ``mjContact`` (dist, pos (3 doubles), geom (2 ints)) and the
    size of one (the stride of ``mjData.contact``)."""

    dist: int
    pos: int
    geom: int
    stride: int


def _word(address: int) -> int:
    return int(np.frombuffer(ctypes.string_at(address, 8), np.uint64)[0])


def _with_contacts(model: mujoco.MjModel) -> mujoco.MjData:
    """A probe whose state has contacts: the model's default pose lowered into the floor."""
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    d.qpos[2] -= 0.05
    mujoco.mj_forward(model, d)
    if d.ncon == 0:
        raise ValueError("the model's default pose lowered 5 cm into the floor has no contact to probe")
    return d


def _wanted(d: mujoco.MjData) -> dict[str, np.uint64]:
    want = {n: np.uint64(getattr(d, n).ctypes.data) for n in ARRAYS}
    want["contact"] = np.uint64(d.contact.dist.ctypes.data)  # dist is mjContact's first field
    want["time"] = np.float64(d.time).view(np.uint64)
    return want


def _find(d: mujoco.MjData, want: dict[str, np.uint64]) -> dict[str, int]:
    """Scan ``d``'s struct from its start, a block at a time, until every field of ``want``
    and ``ncon`` (set to ``_NCON``) is found; never far past the last one (reading beyond
    the struct could leave mapped memory)."""
    found: dict[str, int] = {}
    words = np.zeros(0, np.uint64)
    while len(found) < len(want) + 1 and words.size * 8 < _LIMIT:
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
        ints = np.flatnonzero(words.view(np.int32) == _NCON)
        if "ncon" not in found and ints.size:
            found["ncon"] = int(ints[0]) * 4
    return found


def _check(d: mujoco.MjData, found: dict[str, int]) -> bool:
    want = _wanted(d)
    ok = len(found) == len(want) + 1 and all(
        _word(d._address + found[n]) == want[n] for n in (*ARRAYS, "contact")
    )
    ok = ok and np.frombuffer(ctypes.string_at(d._address + found["time"], 8), np.float64)[0] == d.time
    return ok and np.frombuffer(ctypes.string_at(d._address + found["ncon"], 4), np.int32)[0] == d.ncon


def offsets(model: mujoco.MjModel) -> tuple[Offsets, ContactLayout]:
    """The offsets for ``model``'s data (every field in ``ARRAYS`` non-empty).

    Raises:
      RuntimeError: a field was not found, or not at the same place in a second probe:
        this MuJoCo release lays ``mjData`` out in a way this module does not handle
        (use ``rollout.engine="mjx"``).
    """
    empty = [n for n in ARRAYS if getattr(mujoco.MjData(model), n).size == 0]
    if empty:
        raise ValueError(f"the model's data has no {', '.join(empty)}: the native engine needs them")
    probes = [_with_contacts(model), _with_contacts(model)]  # two addresses: a coincidence cannot pass twice
    ncon = [p.ncon for p in probes]
    probes[0].time, probes[1].time = 271828.18284, -3.25  # values no counter or pointer has
    want = _wanted(probes[0])
    probes[0].ncon = _NCON
    found = _find(probes[0], want)
    probes[0].ncon = ncon[0]
    if not _check(probes[0], found) or not _check(probes[1], found):
        raise RuntimeError(
            f"could not find mjData's fields in MuJoCo {mujoco.__version__} (found {found}); "
            'use rollout.engine="mjx"'
        )
    c = probes[1].contact
    base = c.dist.ctypes.data
    layout = ContactLayout(
        dist=0, pos=c.pos.ctypes.data - base, geom=c.geom.ctypes.data - base, stride=int(c.dist.strides[0])
    )
    return Offsets(**found), layout
