"""Checkpoints of a run: atomic, pickle-free, checked before they are trusted.

A checkpoint is one ``.npz`` file in ``RUN_DIR/checkpoints/``, named by the
generation it resumes at (``ckpt-000040.npz``: generations 0-39 are done):

  state.<path>    every leaf of the EvolveState (the evosax strategy state, the
                  generation counter, the best genome, its fitness and
                  generation), keyed by its pytree path (``jax.tree_util.keystr``)
  metrics.<field> the metrics rows so far, one array per column (int64/float64,
                  so the float32 values round-trip exactly)
  history.<field> every genome that raised the best-so-far fitness so far: generation (n,),
                  genome (n, G), fitness (n,) (best_history.npz is rebuilt from it)
  meta            a JSON string: format, package versions, the resolved config and
                  its hash, the seed, the generation, the run's train key

Every PRNG key of a run is derived from (seed, generation) (``rollout.run_keys``,
``rollout.generation_keys``), so the seed and the generation counter are the
whole random state; the train key is stored to check that this still holds.

Files are written atomically (a temporary file in the same directory, flushed
and fsynced, then renamed over the target, then the directory fsynced): a kill
at any instant leaves the previous checkpoint or the new one, never a torn one.
``np.load(..., allow_pickle=False)`` reads them; nothing is unpickled.
"""

from __future__ import annotations

import contextlib
import json
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from quadstep import atomic, config
from quadstep.errors import CheckpointError, ConfigError
from quadstep.model import rollout
from quadstep.versions import CHECKED

FORMAT = 1
CKPT_DIR = "checkpoints"
KEEP = 3
"""Checkpoints kept (the newest ones); older ones are removed after a new one is durable."""
_NAME = re.compile(r"^ckpt-(\d{6,})\.npz$")
VERSION_KEYS = CHECKED
"""Package versions that must match for a resumed run to continue bit for bit (``quadstep.versions``)."""


# ----------------------------------------------------------------------------- state <-> arrays


def _key_str(path) -> str:

    return jax.tree_util.keystr(path).lstrip(".")


def flatten_state(state: Any) -> dict[str, np.ndarray]:
    """{'state.<path>': array} for every leaf of a pytree (fetched to the host)."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(state))
    return {f"state.{_key_str(p)}": np.asarray(x) for p, x in leaves}


def restore_state(arrays: dict[str, np.ndarray], template: Any, where: str = "checkpoint") -> Any:
    """The pytree ``template`` with its leaves replaced by ``arrays`` (from flatten_state).

    Every leaf must be present with the template's shape and dtype; the leaves
    come back as numpy arrays.  Raises CheckpointError naming the first mismatch.
    """
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for p, t in leaves:
        name = f"state.{_key_str(p)}"
        if name not in arrays:
            raise CheckpointError(
                f"{where} has no {name}: it was written for another strategy or state layout"
            )
        v, t = arrays[name], np.asarray(jax.device_get(t))
        if v.shape != t.shape or v.dtype != t.dtype:
            raise CheckpointError(
                f"{where}: {name} is {v.dtype}{list(v.shape)}, this run needs {t.dtype}{list(t.shape)}"
            )
        out.append(v)
    known = {f"state.{_key_str(p)}" for p, _ in leaves}
    extra = sorted(k for k in arrays if k.startswith("state.") and k not in known)
    if extra:
        raise CheckpointError(f"{where} holds state this run does not have: {', '.join(extra[:3])}")
    return jax.tree_util.tree_unflatten(treedef, out)


def _metric_arrays(metrics: list[dict], fields: tuple[str, ...]) -> dict[str, np.ndarray]:
    out = {}
    for f in fields:
        col = [row.get(f, np.nan) for row in metrics]  # a column added since an old row was written
        # one dtype per column that gives the rows' Python types back (bool, int, float)
        if col and all(isinstance(v, bool) for v in col):
            kind = np.bool_
        elif col and all(isinstance(v, int) for v in col):
            kind = np.int64
        else:
            kind = np.float64
        out[f"metrics.{f}"] = np.asarray(col, kind)
    return out


def _metric_rows(z: dict[str, np.ndarray], fields: list[str], n: int, where: str) -> list[dict]:
    cols = {}
    for f in fields:
        a = z.get(f"metrics.{f}")
        if a is None or a.shape != (n,):
            raise CheckpointError(f"{where}: metrics column {f!r} is missing or not {n} rows long")
        cols[f] = a.tolist()
    return [{f: cols[f][i] for f in fields} for i in range(n)]


# ----------------------------------------------------------------------------- save / load


def path_for(run_dir: str | Path, generation: int) -> Path:
    return Path(run_dir) / CKPT_DIR / f"ckpt-{generation:06d}.npz"


def listing(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(generation, path) of every checkpoint in run_dir, newest first (temporary files skipped)."""
    d = Path(run_dir) / CKPT_DIR
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found, reverse=True)


def train_key_data(seed: int) -> list[int]:

    return np.asarray(jax.random.key_data(rollout.run_keys(seed).train)).tolist()


def save(
    run_dir: str | Path,
    state: Any,
    metrics: list[dict],
    fields: tuple[str, ...],
    cfg_dict: dict,
    seed: int,
    versions: dict[str, str],
    keep: int = KEEP,
    history: Sequence[tuple[int, np.ndarray, float]] = (),
) -> Path:
    """Write the checkpoint of ``state`` (an EvolveState) atomically; keep the newest ``keep``.

    metrics: the rows so far (one dict per finished generation, keys ``fields``).
    history: the best-so-far records so far, (generation, genome (G,), fitness E).
    Returns the checkpoint's path.
    """
    arrays = flatten_state(state)
    generation = int(arrays["state.generation"])
    if len(metrics) != generation:
        raise ValueError(f"{len(metrics)} metrics rows for {generation} finished generations")
    arrays.update(_metric_arrays(metrics, fields))
    n_genes = int(np.asarray(arrays["state.best_genome"]).shape[-1])
    arrays["history.generation"] = np.array([h[0] for h in history], np.int32)
    arrays["history.genome"] = np.array([h[1] for h in history], np.float32).reshape(len(history), n_genes)
    arrays["history.fitness"] = np.array([h[2] for h in history], np.float32)
    meta = {
        "format": FORMAT,
        "generation": generation,
        "seed": int(seed),
        "train_key": train_key_data(seed),
        "versions": versions,
        "config_hash": config.digest(cfg_dict),
        "config": cfg_dict,
        "metric_fields": list(fields),
    }
    arrays["meta"] = np.array(json.dumps(meta))
    path = path_for(run_dir, generation)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.atomic_write(path, lambda fh: np.savez(fh, **arrays))
    for _, old in listing(run_dir)[keep:]:
        with contextlib.suppress(OSError):
            old.unlink()
    return path


@dataclass
class Checkpoint:
    """A checkpoint read back and checked.

    state: the EvolveState (numpy leaves, in the template's structure).
    metrics: the rows of generations 0 .. generation-1.  generation: the next
    generation to run.  seed, meta: as saved.  path: where it was read from.
    """

    state: Any
    metrics: list[dict]
    generation: int
    seed: int
    meta: dict
    path: Path
    history: list | None = None


def read(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of a checkpoint file; CheckpointError if it is corrupt or truncated.

    Every member is read in full, so the zip's CRC-32 of each one is checked.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
        if not isinstance(meta, dict):
            raise ValueError("meta is not a JSON object")
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({type(e).__name__}: {e}); "
            "delete it to resume from an older checkpoint, or start over with --overwrite"
        ) from None
    return arrays, meta


def _as_today(saved: dict) -> dict:
    """A checkpoint's config dict with the fields added since filled in (the values its run
    was made with: ``config.from_saved_dict``), as ``config.to_dict`` writes one today; the
    dict as it is where it does not read as a config (the diff then names what differs)."""
    try:
        return config.to_dict(config.from_saved_dict(saved))
    except (ConfigError, AttributeError, TypeError):
        return saved


def check_meta(meta: dict, path: Path, cfg_dict: dict, seed: int, versions: dict[str, str]) -> None:
    """CheckpointError unless the checkpoint is of this config, seed and these package versions."""
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {meta.get('format')!r}; this reads {FORMAT}")
    saved_v = meta.get("versions", {})
    vdiff = [
        f"{k} {saved_v.get(k, '?')} (checkpoint) != {versions.get(k, '?')} (now)"
        for k in VERSION_KEYS
        if k in saved_v and saved_v[k] != versions.get(k)
    ]
    if vdiff:
        raise CheckpointError(
            f"checkpoint {path} was written by other package versions: {'; '.join(vdiff)}; "
            "resume it with those (uv sync --frozen at that commit) or start a new run"
        )
    if meta.get("config_hash") != config.digest(cfg_dict) and (
        diff := config.diff(_as_today(meta.get("config", {})), cfg_dict, ignore=config.RESUMABLE)
    ):
        shown = "; ".join(diff[:5]) + (f"; ... ({len(diff)} keys)" if len(diff) > 5 else "")
        raise CheckpointError(
            f"checkpoint {path} is from another config (checkpoint != this run): "
            f"{shown or 'hash differs'}; resume with the run's own config.json or start a new run"
        )
    if meta.get("seed") != seed:
        raise CheckpointError(f"checkpoint {path} is of seed {meta.get('seed')}, not {seed}")
    if meta.get("train_key") != train_key_data(seed):
        raise CheckpointError(
            f"checkpoint {path}: seed {seed} no longer gives the key it was written with "
            "(another jax PRNG implementation?); start a new run"
        )


def load(path: str | Path, template: Any, cfg_dict: dict, seed: int, versions: dict[str, str]) -> Checkpoint:
    """Read and check one checkpoint against this run's template state, config, seed, versions."""
    path = Path(path)
    arrays, meta = read(path)
    return _checked(arrays, meta, path, template, cfg_dict, seed, versions)


def _checked(arrays, meta, path: Path, template, cfg_dict, seed, versions) -> Checkpoint:
    check_meta(meta, path, cfg_dict, seed, versions)
    state = restore_state(arrays, template, where=f"checkpoint {path}")
    generation = int(arrays["state.generation"])
    if meta.get("generation") != generation:
        raise CheckpointError(f"checkpoint {path} is inconsistent: meta and state disagree on the generation")
    metrics = _metric_rows(arrays, list(meta.get("metric_fields", [])), generation, f"checkpoint {path}")
    return Checkpoint(state, metrics, generation, seed, meta, path, history_of(arrays))


def history_of(arrays: dict[str, np.ndarray]) -> list[tuple[int, np.ndarray, float]] | None:
    """The best-so-far records a checkpoint holds (generation, genome (G,), fitness E), or
    None for a checkpoint written before they were stored."""
    if "history.generation" not in arrays:
        return None
    return [
        (int(g), x, float(f))
        for g, x, f in zip(
            arrays["history.generation"], arrays["history.genome"], arrays["history.fitness"], strict=True
        )
    ]


def latest(
    run_dir: str | Path,
    template: Any,
    cfg_dict: dict,
    seed: int,
    versions: dict[str, str],
    warn: Callable[[str], None] = print,
) -> Checkpoint | None:
    """The newest good checkpoint of run_dir, or None if it has none.

    A corrupt or truncated file is skipped (with a warning) in favour of an older
    one; if every file is bad, CheckpointError.  A checkpoint of another config,
    seed or package version is an error, not skipped: the run directory itself
    does not match.
    """
    bad = []
    for _, p in listing(run_dir):
        try:
            arrays, meta = read(p)
        except CheckpointError as e:
            bad.append(str(e))
            warn(f"warning: skipping {e}")
            continue
        return _checked(arrays, meta, p, template, cfg_dict, seed, versions)
    if bad:
        raise CheckpointError(
            bad[0] if len(bad) == 1 else f"no usable checkpoint: {bad[0]} (and {len(bad) - 1} more)"
        )
    return None
