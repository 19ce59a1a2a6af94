"""The run directory: the one table of its files, and every read and write of them.

A run directory holds (``FILES``; ``describe`` prints it):

  config.json       the resolved config (reload it with ``--config``)
  run.json          seed, command line, versions, devices, timings; "finished" once complete
  metrics.csv       one row per generation (``METRIC_FIELDS``)
  best.npz          the champion genome (``np.load(path, allow_pickle=False)``)
  best_history.npz  every genome that raised the best-so-far fitness
  summary.json      the champion judged on held-out starts (``quadstep.runs.judgement``)
  init.npz          what a warm start began from (``quadstep.runs.warm``)
  fitness.png, fitness_spread.png, path.png, joint2.png   the plots
  best.mp4          a video of the champion
  checkpoints/      ckpt-GGGGGG.npz, the newest few (``quadstep.runs.checkpoint``)
  tensorboard/      TensorBoard scalars, with ``--tensorboard``
  eval-*/           episodes written by ``python -m quadstep.evaluate``

Every file is written atomically (``quadstep.atomic``).  Nothing here
imports jax at import time.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import io
import json
import math
import os
import shutil
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from quadstep import atomic
from quadstep import config as config_mod
from quadstep import versions as versions_mod
from quadstep.constants import SEED_MAX
from quadstep.errors import RunError
from quadstep.runs import checkpoint

CONFIG = "config.json"
RUN = "run.json"
METRICS = "metrics.csv"
BEST = "best.npz"
HISTORY = "best_history.npz"
SUMMARY = "summary.json"
INIT = "init.npz"
VIDEO = "best.mp4"
TENSORBOARD = "tensorboard"

FILES: dict[str, str] = {
    CONFIG: "the resolved config (--config it to run again)",
    RUN: "seed, command line, versions, devices, timings",
    METRICS: "one row per generation",
    BEST: "the best genome",
    HISTORY: "every genome that raised the best so far",
    SUMMARY: "the best genome on held-out starts: success, distances",
    INIT: "what a warm start (init_from) began from",
    "fitness.png": "fitness per generation",
    "fitness_spread.png": "the population's fitness spread per generation",
    "path.png": "torso paths from held-out starts, from above",
    "joint2.png": "joint-2 angles, front and hind legs",
    VIDEO: "video of the best individual",
}
"""Every file a training run writes, with what it is."""
DIRS: dict[str, str] = {
    checkpoint.CKPT_DIR: "checkpoints (for --resume)",
    TENSORBOARD: "TensorBoard logs (tensorboard --logdir ...)",
}
"""The directories a training run writes."""
EPISODE_FILES: dict[str, str] = {
    "episode.json": "the episode's figures",
    "episode.mp4": "video of the episode",
    "episode.gif": "the same, as a GIF",
    "path.png": "the torso's path from above",
    "joint2.png": "joint-2 angles, front and hind legs",
    "cpg.png": "CPG outputs and their phase lags",
    "gait.png": "gait diagram: which foot is on the ground when",
    "torso.png": "torso height and pitch",
}
"""The files of an episode directory (``Episode.save``, ``python -m quadstep.evaluate``)."""

METRIC_FIELDS = (
    "generation",
    "best",
    "mean",
    "std",
    "worst",
    "q25",
    "median",
    "q75",
    "best_ever",
    "best_final_distance",
    "best_reached",
    "reached",
    "fallen",
    "unstable",
    "stage",
    "validation_success",
    "wall_s",
    "env_steps_per_s",
    "elapsed_s",
)
"""metrics.csv's columns: ``evolve.GenMetrics`` (fitness E of the population, aggregated
over starts as ``rollout.aggregate`` says); stage, the generation's curriculum stage
(``quadstep.evolve.curriculum``; 0 without one); validation_success, on a block's last row when
``ga.until_success`` is on (NaN otherwise), the highest success rate of the champion
candidates from the validation starts (``quadstep.runs.until_success``; with
``ga.check_first_starts``, a candidate that could no longer pass is rated on the first
starts alone); the block's wall
seconds per generation and env-steps/s; elapsed_s, the wall seconds from the command's
start (compile included, every resumed part added) to the end of that generation.  The
run's time to success is the elapsed_s of the row whose validation_success reached
``ga.stop_rate`` (summary.json's time_to_success_s)."""
WALL_FIELDS = ("wall_s", "env_steps_per_s", "elapsed_s")
"""The metrics columns that depend on the machine, not on the run's config and seed."""


def versions() -> dict[str, str]:
    """``quadstep.versions.versions()``: what run.json records."""
    return dict(versions_mod.versions())


# ----------------------------------------------------------------------------- creating one


def existing(out: Path) -> list[str]:
    """The run files and directories already in out (names; directories end in /)."""
    found = [f for f in FILES if (out / f).exists()]
    if checkpoint.listing(out):
        found.append(checkpoint.CKPT_DIR + "/")
    return found


def _ours(path: Path) -> bool:
    """A config.json or run.json that a quadstep run wrote (so --overwrite may replace it)."""
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    if path.name == RUN:
        return isinstance(d, dict) and isinstance(d.get("seed"), int)

    sections = {f.name for f in dataclasses.fields(config_mod.Config)}
    return (
        isinstance(d, dict)
        and bool(d)
        and set(d) <= sections
        and all(isinstance(v, dict) for v in d.values())
    )


def check_target(out: str | Path, overwrite: bool) -> None:
    """Can a new run be written in ``out``?  Reads only: RunError if out is not a directory,
    holds a run (unless ``overwrite``), holds a config.json or run.json that quadstep did not
    write, or cannot be written to."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"out={out} exists and is not a directory")
    found = existing(out)
    if found and not overwrite:
        raise RunError(
            f"{out} already holds a run ({', '.join(found[:3])}...); choose another out=, "
            f"continue it with resume={out}, or pass overwrite=True to replace it"
        )
    for name in (CONFIG, RUN):
        if (out / name).exists() and not _ours(out / name):
            raise RunError(
                f"{out / name} is not a quadstep config or run record, and a run would replace it; "
                "move it, or choose another out="
            )
    check_writable(out)


def check_writable(out: str | Path) -> None:
    """RunError unless ``out`` (or, if it does not exist yet, its nearest existing parent) is a
    directory this process can create files in.  Leaves nothing behind."""
    out = Path(out)
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise RunError(f"out={out}: {base} is not a directory")
    try:
        atomic.check_can_write(base)
    except OSError as e:
        raise RunError(f"out={out}: cannot write in {base} ({e.strerror}); choose another out=") from None


def owned(out: Path) -> list[Path]:
    """What a run wrote in out: its files, checkpoints, TensorBoard event files, temporaries."""
    paths = [out / f for f in (*FILES, HISTORY) if (out / f).is_file()]
    paths += [p for _, p in checkpoint.listing(out)]
    tb = out / TENSORBOARD
    paths += sorted(tb.glob("events.out.tfevents.*")) if tb.is_dir() else []
    return list(dict.fromkeys(paths))


ASIDE = ".replaced"
"""Where ``--overwrite`` keeps the run it replaces until the new run has finished its first
block of generations (``set_aside``, ``restore``, ``drop_aside``)."""


def _episode_dirs(out: Path) -> list[Path]:
    """The evaluate command's ``eval-*/`` directories of the run in out."""
    return sorted(d for d in out.glob("eval-*") if d.is_dir() and (d / "episode.json").is_file())


def set_aside(out: Path) -> list[Path]:
    """Move the run in out (``owned``, its ``eval-*/`` episodes) into ``out/.replaced/``,
    byte for byte, so that a new run can be written in out and the old one put back
    (``restore``) if the new one fails before its first block is done.  Returns what moved."""
    aside = out / ASIDE
    if aside.exists():
        raise RunError(f"{aside} already holds a replaced run; run the command again to put it back first")
    moved = [*owned(out), *_episode_dirs(out)]
    remove_temporaries(out)
    if not moved:
        return []
    aside.mkdir()
    (aside / _MOVING).touch()  # until every file has moved: nothing in out is the new run's
    for d in DIRS:
        (aside / d).mkdir()
    for p in moved:
        os.replace(p, aside / p.relative_to(out))
    for d in (*(aside / d for d in DIRS), *(out / d for d in DIRS)):
        with contextlib.suppress(OSError):  # not empty: kept
            d.rmdir()
    (aside / _MOVING).unlink()
    atomic.fsync_dir(out)
    return moved


_MOVING, _RESTORING = ".moving", ".restoring"
"""Markers in ``ASIDE`` that make a move that was cut off safe to finish: while either is
there, out holds no file of the new run, so ``restore`` only moves files back."""


def restore(out: Path) -> bool:
    """Put back the run ``set_aside`` kept, removing what the new run wrote since; False if
    there is none.  Safe to run again after it was cut off at any point."""
    aside = out / ASIDE
    if not aside.is_dir():
        return False
    if not ((aside / _MOVING).exists() or (aside / _RESTORING).exists()):
        clear(out)  # the failed run's files
        for d in _episode_dirs(out):  # and its episodes, if any
            shutil.rmtree(d)
        (aside / _RESTORING).touch()
    for entry in sorted(aside.iterdir()):
        if entry.name in DIRS:
            (out / entry.name).mkdir(exist_ok=True)
            for f in sorted(entry.iterdir()):
                os.replace(f, out / entry.name / f.name)
        elif entry.name not in (_MOVING, _RESTORING):  # a file, or an eval-*/ directory moved whole
            os.replace(entry, out / entry.name)
    shutil.rmtree(aside)
    atomic.fsync_dir(out)
    return True


def drop_aside(out: Path) -> None:
    """The new run has finished its first block: the replaced run goes for good."""
    with contextlib.suppress(FileNotFoundError):
        shutil.rmtree(out / ASIDE)


def clear(out: Path) -> list[Path]:
    """Remove what a run wrote in out (``owned``), and the checkpoints/ and tensorboard/
    directories if that leaves them empty; a user's own files stay.  Returns what went."""
    removed = owned(out)
    for p in removed:
        p.unlink()
    remove_temporaries(out)
    for d in DIRS:
        with contextlib.suppress(OSError):  # not empty: someone else's files are in it
            (out / d).rmdir()
    return removed


def remove_temporaries(out: str | Path) -> list[Path]:
    """Delete the temporary files a killed writer left in the run directory and its checkpoints."""
    return atomic.remove_temporaries(out, Path(out) / checkpoint.CKPT_DIR)


@contextlib.contextmanager
def lock(out: str | Path) -> Iterator[Path]:
    """Hold the run directory for this process: a second process (another train, a resume)
    gets RunError instead of writing into a run being written.  An advisory lock (flock) on
    the directory itself: it writes no file, and the OS releases it when the process ends,
    however it ends."""
    out = Path(out)
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunError(
                f"another process is writing {out} (a training run or resume holds it); wait for it "
                "to end, or choose another out="
            ) from None
        yield out
    finally:
        os.close(fd)  # closing the descriptor releases the lock


# ----------------------------------------------------------------------------- config.json, run.json


def write_config(out: Path, cfg_dict: dict[str, Any]) -> None:
    atomic.atomic_write_json(out / CONFIG, cfg_dict)


def write_meta(out: Path, meta: dict[str, Any]) -> None:
    """run.json; one with "finished" marks a complete run, so write it last."""
    atomic.atomic_write_json(out / RUN, strict(meta))


def read_meta(out: Path) -> dict[str, Any]:
    """run.json as a dict; RunError if it is missing or unreadable."""
    try:
        meta = json.loads((out / RUN).read_text())
        seed = meta["seed"]
    except FileNotFoundError:
        raise RunError(f"{out}: no {RUN} (the run's seed): the run never started") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise RunError(f"{out}/{RUN} is unreadable ({e}); start the run again with overwrite=True") from None
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise RunError(
            f"{out}/{RUN} is damaged: its seed {seed!r} is not an integer from 0 to {SEED_MAX}; "
            "start the run again with overwrite=True"
        )
    return meta


def is_finished(out: str | Path) -> bool:
    """The directory holds a complete run (run.json says "finished")."""
    try:
        return bool(json.loads((Path(out) / RUN).read_text()).get("finished"))
    except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, AttributeError):
        return False


@dataclass(frozen=True)
class SavedRun:
    """What a run directory says about its run: config (``core.config.Config``), seed, run.json."""

    dir: Path
    cfg: Any
    seed: int
    meta: dict[str, Any]


def open_run(run_dir: str | Path, overrides: Iterable[str] = ()) -> SavedRun:
    """The config (config.json, with 'section.field=value' ``overrides`` on top) and seed of
    the run in run_dir.  RunError if it holds no run, ConfigError for a bad config."""
    d = Path(run_dir)
    if not d.is_dir():
        raise RunError(f"{d}: no such run directory; train one there with out={d}")
    if not (d / CONFIG).is_file():
        raise RunError(
            f"{d}: it holds no run (no {CONFIG}: it stopped before it started, or it is not a run "
            f"directory); start one there with out={d} overwrite=True"
        )
    cfg = config_mod.override(config_mod.load_saved(d / CONFIG), list(overrides))
    meta = read_meta(d)
    return SavedRun(d, cfg, int(meta["seed"]), meta)


def saved_generations(out: Path) -> int:
    """ga.generations of the run's config.json."""
    return int(json.loads((out / CONFIG).read_text())["ga"]["generations"])


# ----------------------------------------------------------------------------- metrics.csv


def write_metrics(out: Path, rows: list[dict[str, Any]]) -> None:
    """metrics.csv with these rows (a resumed run rewrites the rows its checkpoint holds)."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=METRIC_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    atomic.atomic_write_text(out / METRICS, buf.getvalue())


def metrics_appender(fh: IO[str]) -> csv.DictWriter:
    """A csv writer that appends rows to an open metrics.csv."""
    return csv.DictWriter(fh, fieldnames=METRIC_FIELDS)


def read_metrics(out: str | Path) -> list[dict[str, int | float]]:
    """metrics.csv rows with numbers as int/float ([] if the file is absent)."""
    path = Path(out) / METRICS
    if not path.is_file():
        return []
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            rows.append({k: _number(v) for k, v in r.items()})
    return rows


def _number(v: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(v)
        except (TypeError, ValueError):
            pass
    return v


# ----------------------------------------------------------------------------- genomes


@dataclass(frozen=True)
class Best:
    """best.npz: the champion genome (G,) float32, its training fitness E and generation,
    its mean fitness from the validation starts (NaN when there was no validation)."""

    genome: np.ndarray
    fitness: float
    generation: int
    validation_fitness: float


def write_best(out: Path, best: Best, seed: int) -> None:
    atomic.atomic_write(
        out / BEST,
        lambda fh: np.savez(
            fh,
            genome=best.genome,
            fitness=best.fitness,
            generation=best.generation,
            seed=seed,
            validation_fitness=best.validation_fitness,
        ),
    )


def read_genome(path: str | Path, n_genes: int, what: str | None = None) -> np.ndarray:
    """A genome (n_genes,) float32 from .npz (key "genome", as best.npz) or .npy; RunError if not,
    its message naming the file as ``what`` (default ``genome=PATH``, the argument given)."""
    path = Path(path)
    what = what or f"genome={path}"
    if not path.is_file():
        raise RunError(f"{what}: no such file")
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "genome" not in z:
                    raise RunError(f"{what}: no array named 'genome' in it (has {', '.join(z)})")
                g = np.asarray(z["genome"])
        else:
            g = np.asarray(np.load(path, allow_pickle=False))
    except RunError:
        raise
    except Exception as e:
        raise RunError(f"{what}: not a .npz or .npy genome ({e})") from None
    if g.shape != (n_genes,) or not np.issubdtype(g.dtype, np.floating):
        raise RunError(
            f"{what}: has shape {g.shape} ({g.dtype}); this run's network needs {n_genes} floats "
            "(was it saved with another ann.hidden?)"
        )
    return finite_genome(g, what)


def finite_genome(g: np.ndarray, what: str) -> np.ndarray:
    """g as float32 (G,); RunError if a weight is not finite there (NaN, infinity, or beyond
    float32's range, which the engines compute in)."""
    with np.errstate(over="ignore"):
        g32 = np.asarray(g).astype(np.float32)
    if not np.isfinite(g32).all():
        raise RunError(
            f"{what}: holds weights that are not finite float32 numbers (NaN, inf or beyond 3.4e38)"
        )
    return g32


def write_init(out: Path, genomes: np.ndarray) -> None:
    """init.npz: the genomes a warm start's generation 0 was made of ((P, G) or (G,))."""
    atomic.atomic_write(out / INIT, lambda fh: np.savez(fh, genomes=np.asarray(genomes, np.float32)))


def read_init(out: Path, n_genes: int) -> np.ndarray:
    """init.npz's genomes; RunError if it is missing or not of this network."""
    try:
        with np.load(out / INIT, allow_pickle=False) as z:
            g = np.asarray(z["genomes"])
    except (OSError, KeyError, ValueError) as e:
        raise RunError(
            f"{out / INIT} (what this warm-started run began from) is missing or damaged ({e}); "
            "start the run again with overwrite=True"
        ) from None
    if g.shape[-1:] != (n_genes,) or g.ndim not in (1, 2):
        raise RunError(f"{out / INIT} holds genomes of shape {g.shape}, not of {n_genes} weights")
    return finite_genome(g, str(out / INIT))


def read_best(out: Path, n_genes: int) -> Best | None:
    """best.npz, or None when the run has not written it yet."""
    if not (out / BEST).is_file():
        return None
    try:  # the run's own file, not a genome= the caller gave
        genome = read_genome(out / BEST, n_genes, what=f"{out / BEST} (the run's champion)")
    except RunError as e:
        raise RunError(
            f"{e}; the run directory is damaged or mixed: start the run again with overwrite=True"
        ) from None
    with np.load(out / BEST, allow_pickle=False) as z:
        get = lambda k, d: z[k].item() if k in z else d  # noqa: E731
        return Best(
            genome,
            float(get("fitness", np.nan)),
            int(get("generation", -1)),
            float(get("validation_fitness", np.nan)),
        )


History = list[tuple[int, np.ndarray, float]]
"""best_history.npz as entries (generation, genome (G,), fitness E), oldest first."""


def write_history(out: Path, history: History) -> None:
    gens = np.array([h[0] for h in history], np.int32)
    genomes = np.array([h[1] for h in history], np.float32).reshape(len(history), -1)
    fits = np.array([h[2] for h in history], np.float32)
    atomic.atomic_write(out / HISTORY, lambda fh: np.savez(fh, generation=gens, genome=genomes, fitness=fits))


def read_history(out: Path, before: int | None = None) -> History:
    """The history entries of generations < before (all by default; a resumed run redoes the rest)."""
    path = out / HISTORY
    if not path.is_file():
        return []
    with np.load(path, allow_pickle=False) as z:
        return [
            (int(g), x, float(f))
            for g, x, f in zip(z["generation"], z["genome"], z["fitness"], strict=True)
            if before is None or g < before
        ]


# ----------------------------------------------------------------------------- summary.json


def strict(obj: Any) -> Any:
    """obj with every non-finite float replaced by None: what JSON can hold (NaN is not JSON)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict(v) for v in obj]
    return obj


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """summary.json (strict JSON: a NaN, e.g. no validation fitness, is written as null)."""
    atomic.atomic_write_json(out / SUMMARY, strict(summary))


def read_summary(out: Path) -> dict[str, Any] | None:
    """summary.json, or None when the run has not finished its final judgement."""
    try:
        return json.loads((out / SUMMARY).read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as e:
        raise RunError(f"{out}/{SUMMARY} is unreadable ({e})") from None


# ----------------------------------------------------------------------------- describing one


def describe(out: str | Path, title: str | None = None) -> str:
    """What a run (or episode) directory holds: one line per file, its size and what it is."""
    out = Path(out)
    lines = [title or f"wrote {out}/"]
    if not out.is_dir():
        return lines[0]
    notes = {**EPISODE_FILES, **FILES, **DIRS, "best.gif": "the same, as a GIF"}
    entries = sorted(out.iterdir(), key=lambda p: (p.is_dir(), p.name))
    width = max((len(p.name) for p in entries), default=0) + 1
    for p in entries:
        if p.is_dir():
            size, name = f"{sum(1 for _ in p.iterdir())} files", p.name + "/"
        else:
            size, name = _size(p.stat().st_size), p.name
        lines.append(f"  {name:<{width}} {size:>9}  {notes.get(p.name, '')}".rstrip())
    return "\n".join(lines)


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n} B"
