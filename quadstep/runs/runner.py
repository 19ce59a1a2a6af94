"""One evolution run: compile, loop over generation blocks, write the run directory.

The run directory holds:
  config.json   the resolved config (reload it with ``--config``)
  run.json      seed, command, versions, devices, timings
  metrics.csv   one row per generation (fitness best/mean/std, distances, speed)
  best.npz      the best genome (``np.load(path, allow_pickle=False)``)
  summary.json  the best genome re-evaluated (``quadstep.report``)
  fitness.png, path.png, joint2.png   the plots (paper Figs. 2 and 3)
  fitness_spread.png  the population's fitness spread per generation
  best.mp4      a video of the best individual (``quadstep.video``; video=False skips it)
  checkpoints/  ckpt-GGGGGG.npz, the newest few (``quadstep.checkpoint``): a run
                killed at any moment continues with ``--resume`` bit for bit

jax is imported inside functions: on CPU, XLA's device count must be set
(``devices.configure_host_devices``) before the first import of jax, and the
CLI imports this module first.
"""

from __future__ import annotations

import contextlib
import csv
import json
import platform
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from quadstep import __version__, devices

from quadstep.runs import checkpoint, progress

RUN_FILES = (
    "config.json",
    "run.json",
    "metrics.csv",
    "best.npz",
    "summary.json",
    "fitness.png",
    "path.png",
    "joint2.png",
    "fitness_spread.png",
    "best.mp4",
    "best_history.npz",
)
HISTORY_FILE = "best_history.npz"
"""Every genome that raised the best-so-far fitness: generation (n,), genome (n, G), fitness (n,)."""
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
    "wall_s",
    "env_steps_per_s",
)


class UsageError(ValueError):
    """Bad input from the user: reported in one line, exit code 2."""


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"quadstep": __version__, "python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "absent"
    return out


def prepare_run_dir(out: Path, overwrite: bool) -> None:
    """Create out, refusing one that holds a run unless overwrite (then clear our files)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    existing = [f for f in RUN_FILES if (out / f).exists()]
    if checkpoint.listing(out):
        existing.append(checkpoint.CKPT_DIR + "/")
    if existing and not overwrite:
        raise UsageError(
            f"{out} already holds a run ({', '.join(existing[:3])}...); choose another --out, "
            f"continue it with --resume {out}, or pass --overwrite to replace it"
        )
    out.mkdir(parents=True, exist_ok=True)
    for f in existing:
        if (out / f).is_file():
            (out / f).unlink()
    if overwrite and (out / checkpoint.CKPT_DIR).is_dir():
        shutil.rmtree(out / checkpoint.CKPT_DIR)
    if overwrite and (out / "tensorboard").is_dir():  # a new run's curves, not two runs' mixed
        shutil.rmtree(out / "tensorboard")
    checkpoint.remove_temporaries(out)


@dataclass
class SavedRun:
    """The run in a directory, as --resume reads it: its config, seed and run.json."""

    cfg: object
    seed: int
    meta: dict


def load_run(run_dir: str | Path) -> SavedRun:
    """Config and seed of the run in run_dir (config.json, run.json); UsageError if it holds none."""
    from quadstep.core import config as config_mod

    d = Path(run_dir)
    if not d.is_dir():
        raise UsageError(f"--resume {d}: no such directory; start a run there with --out {d}")
    if not (d / "config.json").is_file() or not (d / "run.json").is_file():
        raise UsageError(
            f"--resume {d}: it holds no run to resume (no config.json or run.json: it stopped "
            f"before it started); start it again with --out {d} --overwrite"
        )
    cfg = config_mod.load(d / "config.json")
    try:
        meta = json.loads((d / "run.json").read_text())
        seed = int(meta["seed"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise UsageError(f"--resume {d}: run.json is unreadable ({e}); start over with --overwrite") from None
    return SavedRun(cfg, seed, meta)


class Interrupted(Exception):
    """A signal (SIGINT, SIGTERM) stopped the run between blocks; a checkpoint was written."""

    def __init__(self, out: Path, generation: int, total: int, signum: int):
        self.out, self.generation, self.total, self.signum = out, generation, total, signum
        super().__init__(
            f"interrupted at generation {generation}/{total}, checkpoint written; "
            f"resume with: python -m quadstep.train --resume {out}"
        )

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


@contextlib.contextmanager
def _deferred_signals(signums=(signal.SIGINT, signal.SIGTERM)):
    """Within the block, SIGINT/SIGTERM are noted (in the yielded list), not raised: the
    generations in flight finish and the loop checkpoints and stops.  A second one
    raises KeyboardInterrupt at once.  Only the main thread can install handlers."""
    caught: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return

    def note(signum, frame):
        if caught:
            raise KeyboardInterrupt
        caught.append(signum)

    old = {s: signal.signal(s, note) for s in signums}
    try:
        yield caught
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@dataclass
class RunResult:
    out: Path
    summary: dict


def _fmt_time(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _strong(tree):
    """The pytree with every leaf a strongly typed array (weak types dropped).

    A fresh state (some leaves built from Python scalars are weakly typed) and a
    state read back from a checkpoint then have the same avals, so one compiled
    block serves both and a resumed run computes exactly what an uninterrupted one does.
    """
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def _write_metrics(path: Path, rows: list[dict]) -> None:
    import io

    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=METRIC_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    checkpoint.atomic_write_text(path, buf.getvalue())


def metric_row(m, j: int) -> dict:
    """Row j of a block's GenMetrics as Python scalars (without the best genome)."""
    import numpy as np

    return {f: np.asarray(getattr(m, f)[j]).item() for f in m._fields if f != "best_genome"}


def _write_history(path: Path, history: list) -> None:
    import numpy as np

    gens = np.array([h[0] for h in history], np.int32)
    genomes = np.array([h[1] for h in history], np.float32).reshape(len(history), -1)
    fits = np.array([h[2] for h in history], np.float32)
    checkpoint.atomic_write(path, lambda fh: np.savez(fh, generation=gens, genome=genomes, fitness=fits))


def _read_history(path: Path, before: int) -> list:
    """The history entries of generations < before (a resumed run redoes the rest)."""
    import numpy as np

    if not path.is_file():
        return []
    with np.load(path, allow_pickle=False) as z:
        return [
            (int(g), x, float(f))
            for g, x, f in zip(z["generation"], z["genome"], z["fitness"], strict=True)
            if g < before
        ]


def _write_json(path: Path, obj) -> None:
    checkpoint.atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def _check_resumable(out: Path, cfg_dict: dict, seed: int) -> dict:
    """run.json of the run in out, after checking that it is this config and seed."""
    from quadstep.core import config as config_mod

    saved = load_run(out)
    diff = checkpoint.config_diff(config_mod.to_dict(saved.cfg), cfg_dict, ignore=checkpoint.EXTENSIBLE)
    if diff:
        raise UsageError(
            f"--resume {out}: these settings differ from the run's config.json (run != given): "
            f"{'; '.join(diff[:5])}; drop them to resume (only --generations may change: it extends "
            "the run), or start a new run with --out"
        )
    if saved.seed != seed:
        raise UsageError(f"--resume {out}: the run has seed {saved.seed}, not {seed}; drop --seed")
    return saved.meta


def saved_generations(out: Path) -> int:
    """ga.generations of the run's config.json."""
    return int(json.loads((Path(out) / "config.json").read_text())["ga"]["generations"])


def run(
    cfg,
    seed: int,
    out: str | Path,
    *,
    overwrite: bool = False,
    resume: bool = False,
    checkpoint_every: int | None = None,
    keep_checkpoints: int = checkpoint.KEEP,
    plots: bool = True,
    video: bool = True,
    n_devices: int | None = None,
    log: Callable[[str], None] | progress.Reporter = print,
    argv: list[str] | None = None,
) -> RunResult:
    """Evolve with cfg and seed; write the run directory ``out``; return its summary.

    checkpoint_every: generations between checkpoints (default: every block of
    ``ga.generations_per_call``); one is always written at the end and on SIGINT
    or SIGTERM, after which ``Interrupted`` is raised.  resume: continue the run
    in ``out`` (same cfg and seed) from its newest good checkpoint, or from the
    start if it has none; the result is bit for bit that of an uninterrupted run.
    Bad input raises ConfigError, WorldError, UsageError or CheckpointError
    before anything in ``out`` is written.  video: film the best individual
    (best.mp4).  log: a ``progress.Reporter`` (bar, lines, quiet), or any
    callable taking a line of text.
    """
    import jax
    import numpy as np

    from quadstep.core import config as config_mod
    from quadstep.core import evolve, rollout
    from quadstep.core import world as world_mod
    from quadstep._mjx import mjx

    config_mod.validate(cfg)
    log = progress.as_reporter(log)
    if checkpoint_every is not None and checkpoint_every < 1:
        raise UsageError(f"--checkpoint-every {checkpoint_every}: must be >= 1 (generations)")
    if keep_checkpoints < 1:
        raise UsageError(f"keep_checkpoints={keep_checkpoints}: must be >= 1")
    every = checkpoint_every or cfg.ga.generations_per_call
    world = world_mod.load(cfg.world)  # before touching out: a bad MJCF writes nothing
    out = Path(out)

    batch, replicated = devices.batch_shardings(n_devices)
    n_dev = 1 if batch is None else batch.mesh.size
    episodes = cfg.ga.population * cfg.rollout.n_starts
    if episodes % n_dev:
        raise UsageError(
            f"population x starts = {episodes} episodes do not split over {n_dev} devices; "
            f"make it a multiple of {n_dev} (or pass --devices 1)"
        )
    vers = versions()
    cfg_dict = config_mod.to_dict(cfg)
    evolver = evolve.Evolver(world, cfg, seed, sharding=batch, replicated=replicated)
    fresh = _strong(evolver.init())

    now = lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z")  # noqa: E731
    argv = argv if argv is not None else sys.argv
    ck = None
    if resume:
        meta = _check_resumable(out, cfg_dict, seed)
        ck = checkpoint.latest(out, fresh, cfg_dict, seed, vers, warn=log)
        if ck is not None and ck.generation > cfg.ga.generations:
            raise UsageError(
                f"--resume {out}: the run is at generation {ck.generation}, past --generations "
                f"{cfg.ga.generations}; a run can be extended, not shortened below what it has done"
            )
        done = ck is not None and ck.generation >= cfg.ga.generations
        if meta.get("finished") and done and (out / "summary.json").is_file():
            log(f"{out} holds a finished run (generation {ck.generation}); nothing to resume")
            return RunResult(out, json.loads((out / "summary.json").read_text()))
        checkpoint.remove_temporaries(out)
        at = ck.generation if ck else 0
        was = saved_generations(out)
        if was != cfg.ga.generations:
            verb = "extending" if cfg.ga.generations > was else "shortening"
            log(f"{verb} {out} from {was} to {cfg.ga.generations} generations")
            meta.setdefault("extended", []).append({"from": was, "to": cfg.ga.generations, "time": now()})
            checkpoint.atomic_write_text(out / "config.json", json.dumps(cfg_dict, indent=2) + "\n")
        meta.setdefault("resumes", []).append({"generation": at, "argv": argv, "time": now()})
        meta.pop("finished", None)
    else:
        prepare_run_dir(out, overwrite)
        meta = {
            "seed": seed,
            "argv": argv,
            "versions": vers,
            "devices": [str(d) for d in jax.local_devices()[:n_dev]],
            "started": now(),
            "episode_steps": rollout.n_steps(cfg),
        }
        # run.json (with the seed) before config.json: a directory with a config.json can be resumed
        _write_json(out / "run.json", meta)
        checkpoint.atomic_write_text(out / "config.json", json.dumps(cfg_dict, indent=2) + "\n")

    put = (lambda x: jax.device_put(x, replicated)) if replicated is not None else (lambda x: x)
    mx = put(mjx.put_model(world.model))
    state = put(_strong(ck.state) if ck else fresh)
    metrics: list[dict] = list(ck.metrics) if ck else []
    _write_metrics(out / "metrics.csv", metrics)
    _write_json(out / "run.json", meta)
    total = np.int32(cfg.ga.generations)
    start_gen = int(state.generation)

    steps_per_gen = episodes * rollout.n_steps(cfg)
    gen_walls: list[float] = []
    t_run = time.perf_counter()
    if start_gen >= cfg.ga.generations:
        log(f"resumed at generation {start_gen}: every generation is done; finishing the run")
    else:
        t0 = time.perf_counter()
        log(f"compiling {cfg.ga.generations_per_call} generations as one call (cached for these shapes)...")
        block = evolver.block.lower(mx, state, total).compile()
        meta["compile_s"] = round(time.perf_counter() - t0, 2)
        resumed = (
            f"resumed at generation {start_gen} ({ck.path.name if ck else 'no checkpoint yet'}); "
            if resume
            else ""
        )
        log(
            f"quadstep {__version__}: seed {seed}, population {cfg.ga.population} x {cfg.rollout.n_starts} "
            f"starts, {cfg.ga.generations} generations of {rollout.n_steps(cfg)} steps on {n_dev} "
            f"device(s); {resumed}compiled in {meta['compile_s']:.1f} s -> {out}"
        )
        last_ckpt = start_gen
        history = _read_history(out / HISTORY_FILE, before=start_gen)
        with _deferred_signals() as caught, open(out / "metrics.csv", "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=METRIC_FIELDS)
            t_run = time.perf_counter()
            while int(state.generation) < cfg.ga.generations:
                t = time.perf_counter()
                state, m = block(mx, state, total)
                m = jax.device_get(m)
                wall = time.perf_counter() - t
                n = min(cfg.ga.generations_per_call, cfg.ga.generations - int(m.generation[0]))
                per_gen = wall / n
                gen_walls.append(per_gen)
                for j in range(n):
                    row = metric_row(m, j)
                    row.update(wall_s=round(per_gen, 4), env_steps_per_s=round(steps_per_gen / per_gen))
                    writer.writerow(row)
                    if row["best"] > (metrics[-1]["best_ever"] if metrics else -np.inf):
                        history.append((row["generation"], np.asarray(m.best_genome[j]), row["best"]))
                    metrics.append(row)
                fh.flush()
                _write_history(out / HISTORY_FILE, history)
                gen = int(state.generation)
                if caught or gen >= cfg.ga.generations or gen - last_ckpt >= every:
                    checkpoint.save(
                        out, state, metrics, METRIC_FIELDS, cfg_dict, seed, vers, keep=keep_checkpoints
                    )
                    last_ckpt = gen
                last = metrics[-1]
                left = (cfg.ga.generations - last["generation"] - 1) * float(np.median(gen_walls))
                log.generations(metrics[-n:], cfg.ga.generations, steps_per_gen / per_gen, left)
                if caught:
                    raise Interrupted(out, gen, cfg.ga.generations, caught[0])
    run_s = time.perf_counter() - t_run
    meta.setdefault("compile_s", 0.0)

    from quadstep.core import analysis
    from quadstep.runs.report import choose_champion, final_evaluation

    an = analysis.Analyser(world, cfg)
    log(
        f"choosing the champion: the best-so-far genomes and the last generation's best "
        f"{cfg.ga.champion_candidates}, from {cfg.ga.champion_starts} validation starts"
    )
    champion = choose_champion(an, cfg, seed, state, _read_history(out / HISTORY_FILE, before=2**31 - 1))
    best = champion.pop("genome")
    best_fit, best_gen = champion["fitness"], champion["generation"]
    checkpoint.atomic_write(
        out / "best.npz",
        lambda fh: np.savez(
            fh,
            genome=best,
            fitness=best_fit,
            generation=best_gen,
            seed=seed,
            validation_fitness=champion["validation_fitness"],
        ),
    )
    meta.update(
        run_s=round(run_s + (meta.get("run_s", 0.0) if resume else 0.0), 2),  # a resumed run: both parts
        generations=cfg.ga.generations,
        median_env_steps_per_s=round(float(np.median([r["env_steps_per_s"] for r in metrics]))),
    )
    log.close()  # the bar ends here; what follows prints plain lines
    log(
        f"final evaluation: the best genome from {cfg.success.heldout_starts} held-out starts"
        + (", and its video" if video else "")
    )
    summary = final_evaluation(
        world, cfg, seed, best, best_fit, best_gen, out, plots, metrics, video, analyser=an
    )
    summary["champion"] = champion
    if "error" in summary.get("video", {}):
        log(f"warning: {summary['video']['error']}")
    summary["run"] = {k: meta[k] for k in ("compile_s", "run_s", "median_env_steps_per_s")}
    _write_json(out / "summary.json", summary)
    meta["finished"] = now()
    _write_json(out / "run.json", meta)  # last: a run.json with "finished" marks a complete run
    h = summary["heldout"]
    log(
        f"done in {_fmt_time(run_s)}: best E {best_fit:.1f} (generation {best_gen}; re-run alone "
        f"{summary['reevaluation']['fitness']:.1f}), held-out success {h['successes']}/{h['starts']}, "
        f"final distance {h['median_final_distance']:.2f} m (started {world.start_distance:.2f} m); "
        f"wrote {out}"
    )
    return RunResult(out, summary)
