"""Traced programs kept on disk, beside JAX's compilation cache.

JAX's persistent compilation cache keeps what XLA compiled, but every process still
traces and lowers the Python first: for the MJX analysis rollout that is 10-12 s on 2 CPU
cores (MJX's forward pass traced under ``vmap``), paid again by every training run's end,
every ``quadstep.evaluate`` and every resume.  ``cached_jit`` keeps the lowered program
(``jax.export``, serialised) in ``<compilation cache>/traced/``; a later process with the
same code, versions, model, settings and argument shapes loads it (well under a second)
and the compilation cache then finds its executable.

Not saved wherever the compilation cache is off: ``--cache-dir ''``, and multi-process
runs (``devices.enable_compilation_cache``).  An entry is keyed by a digest
of everything the trace depends on, so a stale one is never used:

- quadstep's own source (every ``.py`` file of the package), so any edit misses;
- the package versions a run records (``rundir.versions``), the backend and x64;
- what the caller names as closed over (``key``: the config sections, the model's digest);
- the arguments' tree structures, shapes and dtypes.  Objects held in a structure (MJX
  keeps a model's static arrays there) are compared by type only: their content must be
  in ``key`` (``model_digest``).

An unreadable entry is traced again and replaced.  Entries are a few hundred kB each and
are never pruned (as JAX's own cache): delete the directory to reclaim them.  They hold a
pickled pytree structure, so share a cache directory only as you would share the code.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pickle
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import mujoco
import numpy as np

from quadstep import atomic
from quadstep import versions as versions_mod

SUBDIR = "traced"
"""The entries' directory, inside the compilation cache's."""


def cached_jit(
    fn: Callable[..., Any], name: str, key: Any, directory: str | Path | None = None
) -> Callable[..., Any]:
    """``jax.jit(fn)`` whose traced program is kept on disk (module docstring).

    fn: a pure function of pytrees of arrays (no static arguments).  name: the entry's
    file-name prefix.  key: JSON-able, everything ``fn`` closes over that is not in
    quadstep's source (config values, a model digest).  directory: where the entries go
    (default: ``traced/`` in the compilation cache's directory, read at each call; none
    when that cache is off).  Returns a function of the same arguments; each new set of
    argument shapes is looked up (or traced and saved) once per process.

    Without a directory the program is still exported and run from its export, only not
    saved: XLA can round a few float32 results differently for an exported program than
    for the same function jitted directly, so the results never depend on the cache.
    """
    loaded: dict[Any, tuple[Any, Any]] = {}

    def call(*args: Any) -> Any:
        cache = jax.config.values.get("jax_compilation_cache_dir")
        root = Path(directory) if directory is not None else Path(cache) / SUBDIR if cache else None
        leaves, in_tree = jax.tree.flatten(args)
        avals = tuple((tuple(x.shape), str(x.dtype), bool(x.weak_type)) for x in map(jax.typeof, leaves))
        if (in_tree, avals) not in loaded:
            path = None if root is None else root / f"{name}-{_digest(name, key, in_tree, avals)}.bin"
            loaded[in_tree, avals] = _load_or_trace(path, fn, in_tree, leaves)
        run, out_tree = loaded[in_tree, avals]
        return jax.tree.unflatten(out_tree, run(*leaves))

    return call


def model_digest(model: Any) -> str:
    """sha256 of a compiled ``mujoco.MjModel`` (its binary form): every field MJX reads."""
    buf = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return hashlib.sha256(buf.tobytes()).hexdigest()


@functools.cache
def environment() -> str:
    """The digest of quadstep's source and of the versions and settings a trace (or a
    generated kernel) depends on."""
    h = hashlib.sha256()
    package = Path(__file__).resolve().parent
    for f in sorted(package.rglob("*.py")):
        h.update(str(f.relative_to(package)).encode() + b"\0" + f.read_bytes() + b"\0")
    versions = json.dumps(versions_mod.versions(), sort_keys=True)  # the versions a run records
    h.update(f"{versions};{jax.default_backend()};{jax.config.values['jax_enable_x64']}".encode())
    return h.hexdigest()


def _digest(name: str, key: Any, in_tree: Any, avals: tuple) -> str:
    # a structure's static data prints as "<... object at 0x...>" (MJX keeps the model's
    # static arrays so): the address differs every process, and the content is the key's
    structure = re.sub(r" at 0x[0-9a-fA-F]+", "", str(in_tree))
    text = json.dumps([name, key, structure, avals, environment()], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _load_or_trace(
    path: Path | None, fn: Callable[..., Any], in_tree: Any, leaves: list[Any]
) -> tuple[Any, Any]:
    """(jitted call of the flat leaves, the output's tree structure): the entry at path
    when it is readable, else traced now and saved there (path None: not saved)."""
    entry = None if path is None else _load(path)
    if entry is None:
        entry = _trace(fn, in_tree, leaves)
        if entry is None:  # a program jax.export cannot serialise (a custom call it does
            # not list as stable, as some GPU kernels): jitted as it is, traced every process
            return _jit_unexported(fn, in_tree, leaves)
        if path is not None:
            _save(path, *entry)
    exported, out_tree = entry
    return jax.jit(exported.call), out_tree


def _load(path: Path) -> tuple[Any, Any] | None:
    """(jax.export.Exported, output tree structure) saved at path; None when it is absent,
    truncated, or written by another version (then it is traced again and replaced)."""
    try:
        exp_bytes, out_tree = pickle.loads(path.read_bytes())
        return jax.export.deserialize(bytearray(exp_bytes)), out_tree
    except Exception:
        return None


def _flat(fn: Callable[..., Any], in_tree: Any) -> tuple[Callable[..., list[Any]], list[Any]]:
    """fn as a function of flat leaves returning flat leaves, and a one-item list that
    holds the output's tree structure once it has been traced."""
    out_tree: list[Any] = [None]

    def flat(*xs: Any) -> list[Any]:
        out_leaves, out_tree[0] = jax.tree.flatten(fn(*jax.tree.unflatten(in_tree, xs)))
        return out_leaves

    return flat, out_tree


def _trace(fn: Callable[..., Any], in_tree: Any, leaves: list[Any]) -> tuple[Any, Any] | None:
    """(jax.export.Exported, output tree structure) of fn at these leaves' shapes; None
    when jax.export refuses the program."""
    flat, out_tree = _flat(fn, in_tree)
    try:
        exported = jax.export.export(jax.jit(flat))(*leaves)
    except Exception:
        return None
    return exported, out_tree[0]


def _jit_unexported(fn: Callable[..., Any], in_tree: Any, leaves: list[Any]) -> tuple[Any, Any]:
    """(jax.jit of fn over flat leaves, output tree structure), traced once for the latter."""
    flat, out_tree = _flat(fn, in_tree)
    run = jax.jit(flat)
    run.trace(*leaves)
    return run, out_tree[0]


def _save(path: Path, exported: Any, out_tree: Any) -> None:
    """Best effort: a cache that cannot be written (or an entry that cannot be serialised)
    only costs the next process the trace."""
    try:
        data = pickle.dumps((bytes(exported.serialize()), out_tree))
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic.atomic_write_bytes(path, data)
    except Exception:
        pass
