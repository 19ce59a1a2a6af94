"""``python -m quadstep.evaluate RUN_DIR``: watch a trained gait, and read one episode closely.

Loads a run directory (config.json, run.json for the seed, best.npz, or any
genome with ``--genome FILE``), runs one episode of the genome from one of the
seed's held-out starts (``--start N``; ``--starts training`` for the best
generation's own), on MJX (as training did) or on native MuJoCo
(``--engine native``, float64 C physics: does the gait survive a change of
simulator?), prints how it went (success, final distance, when it crossed the
step and reached the goal), and writes into ``RUN_DIR/eval-<engine>-<starts><N>/``
(or ``--out``):

  episode.json  the printed figures
  episode.mp4   the video (``--gif`` adds episode.gif; ``--no-video`` skips it)
  path.png      the torso's path from above, with the step and the goal
  joint2.png    joint-2 angles of the front and hind legs (paper Fig. 3)
  cpg.png       CPG outputs and the legs' phase lags
  gait.png      gait diagram: which foot is on the ground when
  torso.png     torso height and pitch

The same pieces serve notebooks: ``load(run_dir)`` -> ``Run``,
``episode(run, ...)`` -> ``Episode``, ``write_plots``, ``write_video``.
Bad input (no run there, a genome of the wrong size, a start out of range) is
one line on stderr, exit code 2, and writes nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ENGINES = ("mjx", "native")
START_SETS = ("heldout", "training")


class EvaluateError(ValueError):
    """Bad input to the evaluation: reported in one line, exit code 2."""


@dataclass
class Run:
    """A run directory, loaded.

    Attributes:
      dir: the run directory.  cfg: its config (config.json, plus overrides).
      seed: its seed (run.json).  world: the compiled world of cfg.
      genome: (n_genes,) float32, the genome to evaluate.  genome_source: where it came from.
      best: best.npz's fitness and generation ({} for another genome).
      metrics: metrics.csv rows (numbers), [] if absent.
    """

    dir: Path
    cfg: object
    seed: int
    world: object
    genome: np.ndarray
    genome_source: str
    best: dict = field(default_factory=dict)
    metrics: list[dict] = field(default_factory=list)
    _analyser: object = field(default=None, repr=False, compare=False)

    @property
    def dt(self) -> float:
        """Seconds per step."""
        return float(self.world.cfg.timestep)

    def analyser(self):
        """The MJX ``analysis.Analyser`` of this run's config, built once (its rollout compiles
        at the first episode, or loads from the compilation cache)."""
        if self._analyser is None:
            from quadstep.core import analysis

            self._analyser = analysis.Analyser(self.world, self.cfg)
        return self._analyser


def read_metrics(path: str | Path) -> list[dict]:
    """metrics.csv rows with numbers as int/float ([] if the file is absent)."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            row = {}
            for k, v in r.items():
                try:
                    row[k] = int(v)
                except (TypeError, ValueError):
                    try:
                        row[k] = float(v)
                    except (TypeError, ValueError):
                        row[k] = v
            rows.append(row)
    return rows


def read_genome(path: str | Path, n_genes: int) -> np.ndarray:
    """A genome (n_genes,) from .npz (key "genome", as best.npz) or .npy; EvaluateError if not."""
    path = Path(path)
    if not path.is_file():
        raise EvaluateError(f"--genome {path}: no such file")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "genome" not in z:
                    raise EvaluateError(
                        f"--genome {path}: no array named 'genome' in it (has {', '.join(z)})"
                    )
                g = np.asarray(z["genome"])
        else:
            g = np.asarray(np.load(path, allow_pickle=False))
    except EvaluateError:
        raise
    except Exception as e:
        raise EvaluateError(f"--genome {path}: not a .npz or .npy genome ({e})") from None
    if g.shape != (n_genes,) or not np.issubdtype(g.dtype, np.floating):
        raise EvaluateError(
            f"--genome {path}: has shape {g.shape} ({g.dtype}); this run's network needs {n_genes} floats "
            "(was it saved with another ann.hidden?)"
        )
    if not np.isfinite(g).all():
        raise EvaluateError(f"--genome {path}: holds non-finite numbers")
    return g.astype(np.float32)


def load(run_dir: str | Path, genome: str | Path | None = None, overrides: list[str] | tuple = ()) -> Run:
    """Load a run directory: its config (``overrides``: 'section.field=value' on top), seed,
    world, and the genome (best.npz, or the ``genome`` file)."""
    from quadstep.core import config as config_mod
    from quadstep.core import world as world_mod

    d = Path(run_dir)
    if not d.is_dir():
        raise EvaluateError(f"{d}: no such run directory (train one: python -m quadstep.train --out {d})")
    if not (d / "config.json").is_file():
        raise EvaluateError(f"{d}: no config.json, so it holds no run; pass the --out of a training run")
    try:
        cfg = config_mod.override(config_mod.load(d / "config.json"), list(overrides))
        config_mod.validate(cfg)
        world = world_mod.load(cfg.world)
        cfg.video.check(world.model)
    except (config_mod.ConfigError, world_mod.WorldError, ValueError) as e:
        raise EvaluateError(str(e)) from None
    try:
        seed = int(json.loads((d / "run.json").read_text())["seed"])
    except FileNotFoundError:
        raise EvaluateError(f"{d}: no run.json (the run's seed); the run never started") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise EvaluateError(f"{d}/run.json is unreadable ({e})") from None
    best = {}
    if genome is None:
        if not (d / "best.npz").is_file():
            raise EvaluateError(
                f"{d}: no best.npz yet (the run has not finished; resume it with "
                f"python -m quadstep.train --resume {d}), or pass --genome FILE"
            )
        g = read_genome(d / "best.npz", cfg.ann.n_genes)
        with np.load(d / "best.npz", allow_pickle=False) as z:
            best = {k: z[k].item() for k in ("fitness", "generation") if k in z}
        source = str(d / "best.npz")
    else:
        g = read_genome(genome, cfg.ann.n_genes)
        source = str(genome)
    return Run(d, cfg, seed, world, g, source, best, read_metrics(d / "metrics.csv"))


@dataclass
class Episode:
    """One recorded episode.

    Attributes:
      engine: "mjx" or "native".  starts, start: which start ("heldout" or
        "training", and its index).
      summary: ``rollout.Summary`` of numpy scalars ((4,) for foot_on_step).
      trajectory: ``rollout.Trajectory`` of numpy arrays with leading axis T steps.
      dt: seconds per step.  compute_s: wall-clock seconds the episode took to compute
        (compiling included).
    """

    run: Run
    engine: str
    starts: str
    start: int
    summary: object
    trajectory: object
    dt: float
    compute_s: float

    @property
    def success(self) -> bool:
        from quadstep.core import success

        return bool(success.episode_success(self.summary))

    def figures(self) -> dict:
        """What the command prints, as a dict (episode.json)."""
        from quadstep.core import success

        s, dt = self.summary, self.dt
        to_time = lambda i: None if int(i) < 0 else round(int(i) * dt, 3)  # noqa: E731
        # while the episode ran: a creature that fell may still tumble over the face afterwards
        t = self.trajectory
        past_face = np.nonzero((t.pos[:, 0] > self.run.world.cfg.step_x) & t.active)[0]
        return {
            "run": str(self.run.dir),
            "genome": self.run.genome_source,
            "engine": self.engine,
            "start": f"{self.starts} {self.start}",
            "episode_s": round(len(self.trajectory.active) * dt, 3),
            "success": self.success,
            "final_distance_m": round(float(s.final_distance), 4),
            "start_distance_m": round(float(self.run.world.start_distance), 4),
            "min_distance_m": round(float(s.min_distance), 4),
            "torso_over_step_face_s": None if len(past_face) == 0 else round(int(past_face[0]) * dt, 3),
            "time_to_cross_s": to_time(s.steps_to_cross),
            "time_to_goal_s": to_time(s.steps_to_goal),
            "fitness": round(float(s.fitness), 3),
            "fallen": bool(s.fallen),
            "unstable": bool(s.unstable),
            "climb_order": "-".join(success.order_from_first_steps(s.foot_on_step)),
            "compute_s": round(self.compute_s, 2),
        }


def starts_of(run: Run, which: str = "heldout"):
    """The seed's starts: its held-out ones, or those of the generation that scored the best."""
    from quadstep.core import evolve, rollout

    keys = evolve.run_keys(run.seed)
    if which == "heldout":
        return rollout.sample_starts(run.world, run.cfg, keys.heldout, run.cfg.success.heldout_starts)
    if which == "training":
        gen = int(run.best.get("generation", 0))
        _, k, _ = evolve.generation_keys(keys, max(gen, 0))
        return rollout.sample_starts(run.world, run.cfg, k, run.cfg.rollout.n_starts)
    raise EvaluateError(f"--starts {which!r}: choose one of {', '.join(START_SETS)}")


def episode(
    run: Run,
    start: int = 0,
    *,
    starts: str = "heldout",
    engine: str = "mjx",
    seconds: float | None = None,
    analyser=None,
) -> Episode:
    """Run the genome for one episode from start ``start`` of ``starts`` on ``engine``.

    seconds: episode length (default: the run's rollout.episode_seconds).  On MJX
    the jitted analysis rollout is the one training's final evaluation used
    (same config), so the persistent compilation cache usually has it.
    analyser: an ``analysis.Analyser`` of this run's config to reuse (its
    compiled rollout), e.g. ``run.analyser()`` across several episodes.
    """
    import dataclasses

    import jax

    from quadstep.core import analysis

    if engine not in ENGINES:
        raise EvaluateError(f"--engine {engine!r}: choose one of {', '.join(ENGINES)}")
    if seconds is not None:
        if not seconds > 0:
            raise EvaluateError(f"--seconds {seconds}: must be > 0")
        run = dataclasses.replace(
            run,
            cfg=dataclasses.replace(
                run.cfg, rollout=dataclasses.replace(run.cfg.rollout, episode_seconds=seconds)
            ),
        )
    all_starts = starts_of(run, starts)
    n = int(all_starts.qpos.shape[0])
    if not 0 <= start < n:
        raise EvaluateError(f"--start {start}: the run has {n} {starts} starts; choose 0..{n - 1}")
    one = jax.tree.map(lambda x: x[start : start + 1], all_starts)
    t0 = time.perf_counter()
    if engine == "mjx":
        if analyser is None or seconds is not None:
            analyser = run.analyser() if seconds is None else analysis.Analyser(run.world, run.cfg)
        ev = analyser.evaluate(run.genome, one)
    else:
        from quadstep.core import native

        ev = native.evaluate(run.world, run.cfg, run.genome, one, record=True)
    took = time.perf_counter() - t0
    first = lambda x: np.asarray(x)[0]  # noqa: E731
    return Episode(
        run,
        engine,
        starts,
        start,
        jax.tree.map(first, ev.summary),
        jax.tree.map(first, ev.trajectory),
        run.dt,
        took,
    )


def write_plots(ep: Episode, out: str | Path) -> list[Path]:
    """The episode's plots (path, joint2, cpg, gait, torso PNGs) in out."""
    from quadstep.viz import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t, w, dt = ep.trajectory, ep.run.world, ep.dt
    verdict = "succeeds" if ep.success else "does not succeed"
    return [
        plots.path_top_view(
            w, t.pos, t.active, out / "path.png", title=f"Torso path, {ep.starts} start {ep.start}: {verdict}"
        ),
        plots.joint2_angles(t.qpos_joints, t.active, out / "joint2.png", dt),
        plots.cpg_phases(t.cpg_y, t.active, out / "cpg.png", dt),
        plots.gait_diagram(
            t.contact_floor, t.contact_step, t.active, out / "gait.png", dt, int(ep.summary.steps_to_cross)
        ),
        plots.torso_motion(t.pos, t.heading, t.active, out / "torso.png", dt, w.cfg.step_x, w.step_height),
    ]


def write_video(ep: Episode, path: str | Path, cfg=None) -> Path:
    """Film the episode to path (.mp4 or .gif); cfg: a ``video.VideoConfig`` (default the run's)."""
    from quadstep.viz import video

    return video.episode_video(
        ep.run.world,
        ep.trajectory.qpos,
        path,
        cfg=cfg or ep.run.cfg.video,
        timestep=ep.dt,
        active=ep.trajectory.active,
        summary=ep.summary,
    )


def report_text(fig: dict) -> str:
    """The figures as a few aligned lines."""
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    when = lambda s: "never" if s is None else f"at {s:.2f} s"  # noqa: E731
    lines = [
        f"episode: {fig['start']} start, {fig['episode_s']:.1f} s on {fig['engine']} ({fig['genome']})",
        f"  success            {yes(fig['success'])}",
        f"  final distance     {fig['final_distance_m']:.2f} m to the goal (started {fig['start_distance_m']:.2f} m)",
        f"  torso past the step's face  {when(fig['torso_over_step_face_s'])}",
        f"  crossed the step   {when(fig['time_to_cross_s'])} (every foot beyond its face, the last on its top)",
        f"  reached the goal   {when(fig['time_to_goal_s'])}",
        f"  fitness E          {fig['fitness']:.1f}",
        f"  fell / unstable    {yes(fig['fallen'])} / {yes(fig['unstable'])}",
        f"  legs onto the step {fig['climb_order'] or 'none'}",
    ]
    return "\n".join(lines)


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, [], argparse.SUPPRESS):
            return text
        if isinstance(action, argparse._StoreTrueAction):
            return text + " (default: off)"
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m quadstep.evaluate",
        description="Run a trained gait for one episode: print how it went, write plots and a video.",
        formatter_class=_Help,
        epilog="Example: python -m quadstep.evaluate runs/seed0-20261214-120000 --gif --engine native",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory written by python -m quadstep.train")
    p.add_argument(
        "--genome", default=None, help="genome file (.npz with 'genome', or .npy) (default: RUN_DIR/best.npz)"
    )
    p.add_argument("--start", type=int, default=0, help="which start (index into --starts)")
    p.add_argument(
        "--starts",
        choices=START_SETS,
        default="heldout",
        help="the seed's held-out starts (never used in training), or the best generation's own",
    )
    p.add_argument("--engine", choices=ENGINES, default="mjx", help="MJX (as in training) or native MuJoCo")
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="episode length in s (default: the run's rollout.episode_seconds)",
    )
    p.add_argument(
        "--out", default=None, help="output directory (default: RUN_DIR/eval-<engine>-<starts><N>)"
    )
    p.add_argument("--no-video", action="store_true", help="skip episode.mp4")
    p.add_argument("--gif", action="store_true", help="also write episode.gif (smaller, for READMEs)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set video.width=1280 --set video.height=720",
    )
    p.add_argument(
        "--cache-dir",
        default=None,
        help="persistent compilation cache (default ~/.cache/quadstep/jax; '' disables)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from quadstep.runs import progress
    from quadstep.devices import default_cache_dir, enable_compilation_cache

    say = (lambda *_: None) if args.quiet else (lambda s: print(s, flush=True))
    try:
        run = load(args.run_dir, args.genome, args.overrides)
        if args.genome:
            tag = f"-{Path(args.genome).stem}"
        else:
            tag = ""
        out = Path(args.out) if args.out else run.dir / f"eval-{args.engine}-{args.starts}{args.start}{tag}"
        if out.exists() and not out.is_dir():
            raise EvaluateError(f"--out {out} exists and is not a directory")
        enable_compilation_cache(default_cache_dir() if args.cache_dir is None else args.cache_dir)
        best = (
            f", best of generation {run.best['generation']} (E {run.best['fitness']:.1f})" if run.best else ""
        )
        say(f"run {run.dir}: seed {run.seed}{best}; running one episode on {args.engine}...")
        ep = episode(run, args.start, starts=args.starts, engine=args.engine, seconds=args.seconds)
    except EvaluateError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    fig = ep.figures()
    say(report_text(fig))
    out.mkdir(parents=True, exist_ok=True)
    (out / "episode.json").write_text(json.dumps(fig, indent=2) + "\n")
    if not args.no_plots:
        write_plots(ep, out)
    from quadstep.viz import video

    for suffix, wanted in ((".mp4", not args.no_video), (".gif", args.gif)):
        if not wanted:
            continue
        t0 = time.perf_counter()
        try:
            path = write_video(ep, out / f"episode{suffix}")
        except video.VideoError as e:
            print(f"warning: {e}", file=sys.stderr)
            continue
        say(f"rendered {path.name} in {time.perf_counter() - t0:.1f} s")
    say(progress.files_text(out))
    return 0


if __name__ == "__main__":
    from quadstep import devices

    # the device count training ran with: the compilation cache then has the analysis
    # rollout that training's final evaluation compiled
    devices.configure_host_devices()
    sys.exit(main())
