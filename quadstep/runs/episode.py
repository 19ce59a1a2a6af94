"""One episode of a genome, recorded, as an object: figures, plots, video.

``run_episode(run, start, ...)`` (what ``Run.episode`` and ``python -m
quadstep.evaluate`` call) runs a genome from one of its seed's held-out starts
(or the starts of the generation that scored it) on MJX or on native MuJoCo and
returns an ``Episode``: the ``rollout.Summary`` and ``rollout.Trajectory`` of that
episode with what it means (``figures``, ``report``) and how to look at it
(``plot_path``, ``plots``, ``video``).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from quadstep import config as config_mod
from quadstep import constants, engines
from quadstep.errors import ConfigError, RunError
from quadstep.model import rollout, success, terrain
from quadstep.model import world as world_mod
from quadstep.runs import memory, rundir
from quadstep.viz import plots, video

if TYPE_CHECKING:
    from quadstep.model.rollout import Start, Trajectory
    from quadstep.model.rules import Summary
    from quadstep.runs.run import Run

START_SETS = constants.EPISODE_STARTS


@dataclass(frozen=True)
class Episode:
    """One recorded episode.

    Attributes:
      run: the run whose genome walked.  genome: (G,) float32, the genome.
      engine: "mjx" or "native".  starts, start: which start ("heldout" or
        "training", and its index).
      summary: ``rules.Summary`` of numpy scalars ((4,) for foot_on_step).
      trajectory: ``rollout.Trajectory`` of numpy arrays with leading axis T steps.
      dt: seconds per step.  compute_s: wall-clock seconds the episode took to compute
        (compiling included).
      terrain: the episode's drawn terrain (``terrain.TerrainParams`` of scalars; a run
        with ``rollout.random_terrain``), or None for the run's world.
    """

    run: Run
    genome: np.ndarray
    genome_source: str
    engine: str
    starts: str
    start: int
    summary: Summary
    trajectory: Trajectory
    dt: float
    compute_s: float
    terrain: Any = None

    @functools.cached_property
    def world(self) -> Any:
        """The world the episode walked: the run's, or its drawn terrain's own compiled world."""
        if self.terrain is None:
            return self.run.world

        return world_mod.load(terrain.alone(self.run.cfg.world, self.terrain))

    @property
    def success(self) -> bool:
        """Crossed the step and reached the goal without falling (``success.episode_success``)."""
        return bool(success.episode_success(self.summary))

    def figures(self) -> dict[str, Any]:
        """What the evaluate command prints, as a dict (episode.json); times in s, distances in m."""
        s, dt, t, world = self.summary, self.dt, self.trajectory, self.world
        to_time = lambda i: None if int(i) < 0 else round(int(i) * dt, 3)  # noqa: E731
        # while the episode ran: a creature that fell may still tumble over the face afterwards
        past_face = np.nonzero((t.pos[:, 0] > world.cfg.step_x) & t.active)[0]
        return {
            "run": str(self.run.dir),
            "genome": self.genome_source,
            "engine": self.engine,
            "start": f"{self.starts} {self.start}",
            "episode_s": round(len(t.active) * dt, 3),
            "success": self.success,
            "final_distance_m": round(float(s.final_distance), 4),
            "start_distance_m": round(float(world.start_distance), 4),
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

    def report(self) -> str:
        """The figures as a few aligned lines of text."""
        return report_text(self.figures())

    def plot_path(self, path: str | Path | None = None) -> Path:
        """The torso's path from above, with the step and the goal (PNG; default a file in
        the run's eval directory)."""
        path = Path(path) if path is not None else self.default_dir() / "path.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        verdict = "succeeds" if self.success else "does not succeed"
        title = f"Torso path, {self.starts} start {self.start}: {verdict}"
        return plots.path_top_view(self.world, self.trajectory.pos, self.trajectory.active, path, title=title)

    def plots(self, out: str | Path | None = None) -> list[Path]:
        """Every plot of the episode in directory ``out``: path, joint2 (paper Fig. 3), cpg,
        gait and torso PNGs (default: the run's eval directory)."""
        out = Path(out) if out is not None else self.default_dir()
        out.mkdir(parents=True, exist_ok=True)
        t, w, dt = self.trajectory, self.world, self.dt
        return [
            self.plot_path(out / "path.png"),
            plots.joint2_angles(t.qpos_joints, t.active, out / "joint2.png", dt),
            plots.cpg_phases(t.cpg_y, t.active, out / "cpg.png", dt),
            plots.gait_diagram(
                t.contact_floor,
                t.contact_step,
                t.active,
                out / "gait.png",
                dt,
                int(self.summary.steps_to_cross),
            ),
            plots.torso_motion(
                t.pos, t.heading, t.active, out / "torso.png", dt, w.cfg.step_x, w.step_height
            ),
        ]

    def video(self, path: str | Path | None = None, cfg: Any = None) -> Path:
        """Film the episode to path (.mp4 or .gif; default episode.mp4 in the run's eval
        directory); cfg: a ``viz.video.VideoConfig`` (default the run's).  Raises VideoError."""
        path = Path(path) if path is not None else self.default_dir() / "episode.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        return video.episode_video(
            self.world,
            self.trajectory.qpos,
            path,
            cfg=cfg or self.run.cfg.video,
            timestep=self.dt,
            active=self.trajectory.active,
            summary=self.summary,
        )

    def default_dir(self) -> Path:
        """RUN_DIR/eval-<engine>-<starts><N>[-<genome file>]: where the evaluate command writes."""
        champion = self.genome_source == str(self.run.dir / rundir.BEST)
        tag = "" if champion else f"-{Path(self.genome_source).stem}"
        return self.run.dir / f"eval-{self.engine}-{self.starts}{self.start}{tag}"


def starts_of(run: Run, which: str = "heldout") -> Start:
    """The seed's starts: its held-out ones (``success.heldout_starts``), or the
    ``rollout.n_starts`` of the generation that scored the champion ("training")."""
    if which not in ("heldout", "training"):
        raise RunError(f"starts={which!r}: choose one of {', '.join(START_SETS)}")
    gen = max(run.best.generation if run.best is not None else 0, 0)
    return rollout.run_starts(run.world, run.cfg, run.seed, which, gen)


def run_episode(
    run: Run,
    start: int = 0,
    *,
    starts: str = "heldout",
    engine: str = "mjx",
    seconds: float | None = None,
    genome: str | Path | np.ndarray | None = None,
) -> Episode:
    """Run a genome for one episode from start ``start`` of ``starts`` on ``engine``.

    genome: the run's champion (best.npz) by default, or a genome file (.npz with
    "genome", or .npy), or an array (G,).  seconds: episode length (default the run's
    rollout.episode_seconds).  The run's recording engine is used (``Run.engine``): on MJX
    its compiled rollout is the one training's final evaluation used (same config), so the
    persistent compilation cache usually has it.
    """
    if engine not in engines.NAMES:
        raise RunError(f"engine={engine!r}: choose one of {', '.join(engines.NAMES)}")
    if starts not in constants.EPISODE_STARTS:
        raise RunError(f"starts={starts!r}: choose one of {', '.join(constants.EPISODE_STARTS)}")
    if isinstance(start, bool) or not isinstance(start, int | np.integer):
        raise RunError(f"start={start!r}: give the start's index, an integer")
    g, source = run.genome_of(genome)
    if seconds is not None:
        run = run.with_config(_with_seconds(run, seconds))
    all_starts = starts_of(run, starts)
    n = int(all_starts.qpos.shape[0])
    if not 0 <= start < n:
        raise RunError(f"start={start}: the run has {n} {starts} starts; choose 0..{n - 1}")
    one = jax.tree.map(lambda x: x[start : start + 1], all_starts)
    t0 = time.perf_counter()
    ev = run.engine(engine).evaluate(g, one)
    took = time.perf_counter() - t0
    first = lambda x: np.asarray(x)[0]  # noqa: E731
    drawn = None if one.terrain is None else jax.tree.map(first, one.terrain)
    return Episode(
        run, g, source, engine, starts, start,
        jax.tree.map(first, ev.summary), jax.tree.map(first, ev.trajectory), run.dt, took, drawn,
    )  # fmt: skip


def _with_seconds(run: Run, seconds: Any) -> Any:
    """The run's config with episodes of ``seconds``; RunError unless that is a length of
    episode this machine can record."""
    if isinstance(seconds, bool) or not isinstance(seconds, int | float | np.number):
        raise RunError(f"seconds={seconds!r}: give the episode's length in seconds, a number")
    if not (math.isfinite(seconds) and seconds > 0):
        raise RunError(f"seconds={seconds}: must be a finite number > 0")
    try:
        cfg = config_mod.replace(run.cfg, {"rollout.episode_seconds": float(seconds)})
        config_mod.validate(cfg)
    except ConfigError as e:
        raise RunError(f"seconds={seconds}: {e}") from None
    memory.check_recording(cfg, run.world, f"seconds={seconds}")
    return cfg


def report_text(fig: dict[str, Any]) -> str:
    """An episode's figures (``Episode.figures``) as a few aligned lines."""
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    when = lambda s: "never" if s is None else f"at {s:.2f} s"  # noqa: E731
    return "\n".join([
        f"episode: {fig['start']} start, {fig['episode_s']:.1f} s on {fig['engine']} ({fig['genome']})",
        f"  success            {yes(fig['success'])}",
        f"  final distance     {fig['final_distance_m']:.2f} m to the goal (started {fig['start_distance_m']:.2f} m)",
        f"  torso past the step's face  {when(fig['torso_over_step_face_s'])}",
        f"  crossed the step   {when(fig['time_to_cross_s'])} (every foot beyond its face, the last on its top)",
        f"  reached the goal   {when(fig['time_to_goal_s'])}",
        f"  fitness E          {fig['fitness']:.1f}",
        f"  fell / unstable    {yes(fig['fallen'])} / {yes(fig['unstable'])}",
        f"  legs onto the step {fig['climb_order'] or 'none'}",
    ])  # fmt: skip
