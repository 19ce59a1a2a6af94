"""The terrain study: how far the paper's controller family climbs, and one controller for all.

Each case is a config over the default (``CASES``): specialists trained at one step height
(the paper's 1/4 of leg B, leg B / 2 the paper's "higher step", and others), three stairs,
a slope before the step, and generalists trained on terrains drawn per episode
(``rollout.random_terrain``), with and without the optional inputs (``ann.inputs``).
Every run is ``python -m quadstep.train`` (``strategies.train_one``: a subprocess, the
default budget, the stop at a validated success), judged as every run is (held-out
starts, MJX and native).  Then every champion is judged again:

  heights    success from its run's held-out starts on the step at each of ``HEIGHTS``
             (x leg B, the face at world.step_x), in MJX and native MuJoCo, all heights
             as one batch of drawn terrains
  drawn      a generalist's success on held-out terrains (from the held-out key) inside
             its training range and outside it (``OUTSIDE``), in both engines
  limits     in the episodes that fail, where they fail: the highest a front foot rose
             before the step's face (leg reach), the share of control steps with a
             servo at its torque limit (``forcerange``), whether the torso tipped, how
             far it got (its furthest x: which face or stair) and which feet never
             stood on the top

Layout under ``out``: ``<case>/config.json`` and ``<case>/seed<N>/`` (run directories with
``outcome.json``), and ``judged.json``, every judgement above, kept per run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from quadstep import config as config_mod
from quadstep import constants as C
from quadstep import engines
from quadstep.errors import RunError
from quadstep.model import rollout, success, terrain
from quadstep.model import world as world_mod
from quadstep.runs import rundir
from quadstep.runs.run import load
from quadstep.studies import strategies
from quadstep.viz import video

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.runs.run import Run

STAIRS = {"world.terrain": "stairs", "world.stairs": 3, "world.goal_x": 1.6}
SLOPE = {"world.terrain": "slope", "world.slope_deg": 10.0, "world.step_x": 1.0, "world.goal_x": 1.5}
DRAWN = {
    "rollout.random_terrain": True, "rollout.height_min": 0.1, "rollout.height_max": 0.45,
    "ga.generations": 180,  # twice the default budget: a generalist learns every height
}  # fmt: skip
SENSING = "pitch,contacts,ground_ahead"
STRONG = {"world.servo_force": 10.0}  # is torque the limit? the same motors, twice the torque
STRONGER = {"world.servo_force": 15.0}  # does leg B / 2 still fail with three times the torque?


def _climb(key: str, stages: str) -> dict[str, str]:
    """A curriculum (``quadstep.evolve.curriculum``): ``key`` at each of ``stages``, then the case's own."""
    return {"curriculum.key": key, "curriculum.stages": stages}


HALF = {"world.step_height_ratio": 0.5}  # the paper's "higher step": leg B / 2
HALF_CLIMB = {**HALF, **_climb("world.step_height_ratio", "0.25,0.35,0.45")}


HEIGHTS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)
"""Step heights (x leg B) every champion is judged on."""

OUTSIDE = (0.45, 0.6)
"""A generalist's held-out heights outside its training range (x leg B)."""


@dataclass(frozen=True)
class Case:
    """A terrain and what is trained on it: name (its directory), about (the table's line),
    updates (dotted keys over the default config), init (a case whose run of the same seed
    this one warm-starts from; "": none)."""

    name: str
    about: str
    updates: dict[str, Any] = field(default_factory=dict)
    init: str = ""


CASES = (
    Case("h0.25", "the paper's step, 1/4 of leg B (the default)"),
    Case("h0.10", "a step of 0.10 leg B", {"world.step_height_ratio": 0.1}),
    Case("h0.35", "a step of 0.35 leg B", {"world.step_height_ratio": 0.35}),
    Case("h0.45", "a step of 0.45 leg B", {"world.step_height_ratio": 0.45}),
    Case("h0.50", "the paper's 'higher step': leg B / 2", HALF),
    Case("h0.60", "a step of 0.60 leg B", {"world.step_height_ratio": 0.6}),
    Case("stairs3", "three stairs of 1/4 leg B each, 0.3 m runs", STAIRS),
    Case("slope10", "a 10 deg slope over 0.5 m, then the step of 1/4 leg B", SLOPE),
    Case("generalist", "steps of 0.1-0.45 leg B at 0.45-0.75 m, drawn per episode", DRAWN),
    Case("generalist_sensing", "the generalist with torso pitch, foot contacts, ground ahead", {**DRAWN, "ann.inputs": SENSING}),
    Case("h0.35_servo10", "a step of 0.35 leg B, servos of +-10 N m (twice the MJCF's)", {"world.step_height_ratio": 0.35, **STRONG}),
    Case("h0.50_servo10", "leg B / 2, servos of +-10 N m (twice the MJCF's)", {**HALF, **STRONG}),
    Case("stairs3_servo10", "the three stairs, servos of +-10 N m", {**STAIRS, **STRONG}),
    Case("slope10_servo10", "the slope then the step, servos of +-10 N m", {**SLOPE, **STRONG}),
    Case("h0.25_servo10", "the paper's step, servos of +-10 N m", STRONG),
    Case("h0.50_curriculum_servo10", "leg B / 2 after steps of 0.25, 0.35, 0.45 leg B, +-10 N m",
         {**HALF_CLIMB, **STRONG}),
    Case("h0.50_curriculum_servo15", "leg B / 2 after steps of 0.25, 0.35, 0.45 leg B, +-15 N m",
         {**HALF_CLIMB, **STRONGER}),
    Case("h0.50_warm_servo15", "leg B / 2 from h0.50_curriculum_servo15's last population, +-15 N m",
         {**HALF, **STRONGER}, init="h0.50_curriculum_servo15"),
    Case("stairs3_curriculum_servo10", "the three stairs after one, then two, +-10 N m",
         {**STAIRS, **STRONG, **_climb("world.stairs", "1,2")}),
    Case("slope10_curriculum_servo10", "the slope then the step after slopes of 3 and 6 deg, +-10 N m",
         {**SLOPE, **STRONG, **_climb("world.slope_deg", "3,6")}),
    Case("generalist_curriculum_servo10", "the generalist, its range's top at 0.25, then 0.35, then 0.45, +-10 N m",
         {**DRAWN, **STRONG, **_climb("rollout.height_max", "0.25,0.35")}),
)  # fmt: skip


def case(name: str) -> Case:
    for c in CASES:
        if c.name == name:
            return c
    raise RunError(f"unknown terrain case {name!r}; the cases: {', '.join(c.name for c in CASES)}")


def case_config(c: Case) -> Config:
    """The case's config: the default with its updates and the stop at success."""
    cfg = config_mod.default_config().replace({**c.updates, "ga.until_success": True})
    config_mod.validate(cfg)
    return cfg


def train(cases: list[Case], seeds: list[int], out: Path, log=print) -> None:
    """Train (or keep) every case's run of every seed (``strategies.train_one``), a seed's
    cases in the order given: a warm-started case after the case it starts from."""
    for seed in seeds:
        for c in cases:
            init = out / c.init / f"seed{seed}" if c.init else None
            if init is not None and not (init / strategies.OUTCOME).is_file():
                raise RunError(
                    f"case {c.name} starts from {init}, which has not finished: train case "
                    f"{c.init} on seed {seed} first (name it before {c.name} in --cases)"
                )
            strategies.train_one(case_config(c), seed, out / c.name / f"seed{seed}", log=log, init=init)


def drawn_starts(run: Run, ratios: np.ndarray, face_x: float | None = None):
    """The run's held-out starts, every one on each step height of ``ratios`` (H,) at
    ``face_x`` (default: the run's world.step_x): a ``rollout.Start`` of H x n episodes."""
    base = rollout.run_starts(run.world, run.cfg, run.seed, "heldout")
    n, h = int(base.qpos.shape[0]), len(ratios)
    tile = lambda a: np.tile(np.asarray(a), (h,) + (1,) * (np.ndim(a) - 1))  # noqa: E731
    x = run.cfg.world.step_x if face_x is None else face_x
    params = terrain.TerrainParams(
        np.repeat(np.asarray(ratios, np.float32), n), np.full(h * n, x, np.float32)
    )
    return rollout.Start(tile(base.qpos), type(base.cpg)(*(tile(a) for a in base.cpg)), params)


class Judge:
    """Both engines' episodes of one genome from a batch of starts with drawn terrains, for
    every run of one world kind and network (built once: the batch and the compiled code)."""

    def __init__(self, cfg: Config, n: int):

        self.world = world_mod.load(cfg.world)
        self.cfg, self.n = cfg, n
        drawn = cfg.replace({"rollout.random_terrain": True})  # every episode on its own terrain
        self._mjx = engines.make(self.world, drawn, 1, n, name="mjx", record=True)
        self._native = engines.make(self.world, drawn, 1, n, name="native")

    def run(self, genome: np.ndarray, starts) -> dict[str, Any]:
        """{"mjx": (summary, trajectory), "native": summary} of numpy arrays (n, ...)."""
        m = self._mjx.evaluate(genome, starts)
        return {"mjx": (m.summary, m.trajectory), "native": self._native.evaluate(genome, starts).summary}


def limits(world, summary, traj, ok: np.ndarray) -> dict[str, float | None]:
    """Where the failing episodes (``~ok``) of one height fail (module docstring)."""
    bad = ~ok
    if not bad.any():
        return {"front_foot_max_m": None, "servo_saturated": None, "fallen": 0.0, "torso_x_max_m": None,
                "never_on_top": None}  # fmt: skip
    front = [C.LEGS.index(leg) for leg in ("FL", "FR")]
    foot = traj.foot_pos[bad][:, :, front]  # (b, T, 2, 3)
    before = foot[..., 0] < world.cfg.step_x  # a foot still in front of the face
    lift = np.where(before & traj.active[bad][:, :, None], foot[..., 2], np.nan)
    lift = lift.reshape(len(lift), -1)
    lift = np.nanmax(np.where(np.isnan(lift).all(axis=1, keepdims=True), 0.0, lift), axis=1)
    kp = world.model.actuator_gainprm[:, 0]
    force = np.abs(kp * (traj.ctrl[bad] - traj.qpos_joints[bad]))
    limit = world.model.actuator_forcerange[:, 1]
    saturated = (force >= 0.999 * limit).any(axis=-1) & traj.active[bad]
    furthest = np.where(traj.active[bad], traj.pos[bad][..., 0], -np.inf).max(axis=1)
    on_top = np.asarray(summary.foot_on_step)[bad] >= 0  # (b, 4): the foot stood on the top
    return {
        "front_foot_max_m": float(np.median(lift)),
        "servo_saturated": float(saturated.sum() / max(traj.active[bad].sum(), 1)),
        "fallen": float(np.asarray(summary.fallen)[bad].mean()),
        "torso_x_max_m": float(np.median(furthest)),
        "never_on_top": {leg: float(1 - on_top[:, i].mean()) for i, leg in enumerate(C.LEGS)},
    }


def judge_key(cfg: Config) -> tuple:
    """What a ``Judge`` is compiled from: the config's world (its step's height and face
    cleared: every episode brings its own terrain), network, oscillators, fitness and episode
    length.  Runs with equal keys share one judge."""
    import dataclasses

    world = dataclasses.replace(cfg.world, step_height_ratio=0.0, step_x=0.0)
    return world, cfg.ann, cfg.cpg, cfg.fitness, cfg.rollout.episode_seconds


def judge_run(judge: Judge, run: Run) -> dict[str, Any]:
    """A champion on every height of ``HEIGHTS`` in both engines, with the failures' limits;
    for a generalist also on held-out drawn terrains inside and outside its range."""
    n = run.cfg.success.heldout_starts
    starts = drawn_starts(run, np.array(HEIGHTS))
    got = judge.run(run.best_genome, starts)
    s, t = got["mjx"]
    ok = success.episode_success(s).reshape(len(HEIGHTS), n)
    ok_nat = success.episode_success(got["native"]).reshape(len(HEIGHTS), n)
    rows = []
    for i, h in enumerate(HEIGHTS):
        sl = slice(i * n, (i + 1) * n)
        pick = lambda tree, sl=sl: type(tree)(*(np.asarray(a)[sl] for a in tree))  # noqa: E731
        rows.append({
            "height": h, "step_top_m": h * judge.world.leg_b_length,
            "mjx": float(ok[i].mean()), "native": float(ok_nat[i].mean()),
            **limits(judge.world, pick(s), pick(t), ok[i]),
        })  # fmt: skip
    out = {"heights": rows}
    if run.cfg.rollout.random_terrain:
        ranges = {"inside": (run.cfg.rollout.height_min, run.cfg.rollout.height_max), "outside": OUTSIDE}
        held = []
        for lo, hi in ranges.values():
            cfg = run.cfg.replace({"rollout.height_min": lo, "rollout.height_max": hi})
            held.append(rollout.run_starts(run.world, cfg, run.seed, "heldout"))
        # both ranges' n starts in one of the judge's batches (len(HEIGHTS) x n episodes)
        both = judge.run(run.best_genome, _padded(jax.tree.map(lambda *a: np.concatenate(a), *held), judge.n))
        ok_mjx, ok_nat = success.episode_success(both["mjx"][0]), success.episode_success(both["native"])
        x, dx = run.cfg.world.step_x, run.cfg.rollout.step_x_noise
        for i, (name, (lo, hi)) in enumerate(ranges.items()):
            sl = slice(i * n, (i + 1) * n)
            out[name] = {
                "range": [lo, hi, x - dx, x + dx],
                "mjx": float(ok_mjx[sl].mean()),
                "native": float(ok_nat[sl].mean()),
            }
    return out


def _padded(starts, n: int):
    """Starts repeated up to n episodes (the judge's batch size)."""
    k = int(starts.qpos.shape[0])
    reps = -(-n // k)
    return jax.tree.map(lambda a: np.concatenate([np.asarray(a)] * reps)[:n], starts)


def judge_all(out: Path, cases: list[Case], seeds: list[int], log=print) -> dict[str, Any]:
    """Judge every trained run (kept in ``out/judged.json``; a run judged before is kept)."""
    path = out / "judged.json"
    judged = json.loads(path.read_text()) if path.is_file() else {}
    judges: dict[tuple, Judge] = {}
    for c in cases:
        for seed in seeds:
            key = f"{c.name}/seed{seed}"
            d = out / c.name / f"seed{seed}"
            if key in judged or not (d / "outcome.json").is_file():
                continue
            run = load(d)
            which = judge_key(run.cfg)
            if which not in judges:
                judges[which] = Judge(run.cfg, len(HEIGHTS) * run.cfg.success.heldout_starts)
            judged[key] = {
                "outcome": json.loads((d / "outcome.json").read_text()),
                **judge_run(judges[which], run),
            }
            path.write_text(json.dumps(judged, indent=1) + "\n")
            best = max(r["mjx"] for r in judged[key]["heights"])
            log(f"{key}: judged on {len(HEIGHTS)} heights (best {best:.0%} MJX)")
    return judged


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:.0%}"


def table(judged: dict[str, Any], cases: list[Case]) -> str:
    """Markdown: each run's own judgement, and its success on each height (MJX / native)."""
    head = (
        "| run | about | own held-out (MJX / native) | time to success | "
        + " | ".join(f"{h:g}" for h in HEIGHTS)
        + " |"
    )
    lines = [head, "|" + "---|" * (4 + len(HEIGHTS))]
    for c in cases:
        for key in sorted(k for k in judged if k.split("/")[0] == c.name):
            j, o = judged[key], judged[key]["outcome"]
            t = o.get("time_to_success_s")
            cells = " | ".join(f"{_pct(r['mjx'])} / {_pct(r['native'])}" for r in j["heights"])
            lines.append(
                f"| {key} | {c.about} | {_pct(o['heldout_mjx'])} / {_pct(o['heldout_native'])} | "
                f"{'never' if t is None else f'{t:.0f} s'} | {cells} |"
            )
    return "\n".join(lines) + "\n"


def passed(j: dict[str, Any]) -> bool:
    """A judged run meets its case's goal: >= 80 % of its held-out starts in both engines; a
    generalist, of held-out (terrain, start) pairs inside its range."""
    if "inside" in j:
        return j["inside"]["mjx"] >= GOAL and j["inside"]["native"] >= GOAL
    return j["outcome"]["heldout_mjx"] >= GOAL and j["outcome"]["heldout_native"] >= GOAL


GOAL = success.SuccessConfig.rate
"""The success a case's goal asks, in each engine: the default ``success.rate`` (the paper's 80 %)."""


def case_table(out: Path, judged: dict[str, Any], cases: list[Case]) -> str:
    """Markdown, one row per case run: its servos, the seeds that meet its goal (``passed``),
    each seed's success in both engines (a generalist's: inside its range), the median time
    to success of those that passed and, for a curriculum, each seed's last stage reached."""
    lines = [
        "| case | terrain | servos | seeds passed | success per seed, MJX / native | median time to success | stages reached |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in cases:
        keys = sorted(
            (k for k in judged if k.split("/")[0] == c.name), key=lambda k: int(k.split("seed")[-1])
        )
        if not keys:
            continue
        cfg = case_config(c)
        ok = [passed(judged[k]) for k in keys]
        rates = []
        for k in keys:
            j = judged[k]
            m, n = (j["inside"]["mjx"], j["inside"]["native"]) if "inside" in j else (
                j["outcome"]["heldout_mjx"], j["outcome"]["heldout_native"])  # fmt: skip
            rates.append(f"{_pct(m)} / {_pct(n)}")
        times = [judged[k]["outcome"]["time_to_success_s"] for k, y in zip(keys, ok, strict=True) if y]
        times = [t for t in times if t is not None]
        stages = "–"
        if cfg.curriculum.key:
            reached = []
            for k in keys:
                figures = rundir.read_summary(out / k).get("curriculum", {}).get("stages", [])
                top = [f for f in figures if f["passed"]]
                reached.append(f"{top[-1]['value']:g}" if top else "none")
            stages = f"{cfg.curriculum.key.split('.')[1]} passed: " + ", ".join(reached)
        lines.append(
            f"| `{c.name}` | {c.about} | ±{cfg.world.servo_force or 5:g} N·m | {sum(ok)} of {len(keys)} | "
            f"{'; '.join(rates)} | {f'{np.median(times):.0f} s' if times else '–'} | {stages} |"
        )
    return "\n".join(lines) + "\n"


def generalist_table(judged: dict[str, Any]) -> str:
    """Markdown: the generalists on held-out drawn terrains inside and outside their range."""
    lines = [
        "| run | inside: heights, faces | MJX | native | outside: heights | MJX | native |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, j in sorted(judged.items()):
        if "inside" not in j:
            continue
        i, o = j["inside"], j["outside"]
        lines.append(
            f"| {key} | {i['range'][0]:g}–{i['range'][1]:g} leg B, {i['range'][2]:g}–{i['range'][3]:g} m | "
            f"{_pct(i['mjx'])} | {_pct(i['native'])} | {o['range'][0]:g}–{o['range'][1]:g} leg B | "
            f"{_pct(o['mjx'])} | {_pct(o['native'])} |"
        )
    return "\n".join(lines) + "\n"


def limits_table(judged: dict[str, Any], key: str) -> str:
    """Markdown: where one run's failing episodes fail, per height."""
    lines = [
        "| height (leg B) | success MJX | front foot's highest before the face (m) | step top (m) | "
        "servo at its limit | fell | torso's furthest x (m) | never on the top: FL / FR / HL / HR |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in judged[key]["heights"]:
        foot = "–" if r["front_foot_max_m"] is None else f"{r['front_foot_max_m']:.3f}"
        x = r.get("torso_x_max_m")  # judgements made before it was measured lack it
        legs = r.get("never_on_top")
        lines.append(
            f"| {r['height']:g} | {_pct(r['mjx'])} | {foot} | {r['step_top_m']:.3f} | "
            f"{_pct(r['servo_saturated'])} | {_pct(r['fallen'])} | {'–' if x is None else f'{x:.2f}'} | "
            f"{'–' if not legs else ' / '.join(_pct(legs[leg]) for leg in C.LEGS)} |"
        )
    return "\n".join(lines) + "\n"


def plot_heights(judged: dict[str, Any], path: Path) -> Path:
    """Success (MJX) against step height, one line per run: specialists and generalists."""
    matplotlib.use("Agg")

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for key, j in sorted(judged.items()):
        name = key.split("/")[0]
        if name.startswith(("stairs", "slope")):
            continue
        style = dict(lw=2.2, color="k") if name.startswith("generalist") else dict(lw=1.2, alpha=0.8)
        if name == "generalist_sensing":
            style = dict(lw=2.2, color="tab:red")
        hs = [r["height"] for r in j["heights"]]
        ax.plot(hs, [r["mjx"] for r in j["heights"]], marker="o", ms=3, label=key, **style)
    ax.axhline(GOAL, color="0.5", ls=":", lw=1)
    ax.axvspan(
        DRAWN["rollout.height_min"],
        DRAWN["rollout.height_max"],
        color="0.9",
        zorder=0,
        label="generalists' range",
    )
    ax.set_xlabel("step height (x leg B)")
    ax.set_ylabel("held-out success (MJX)")
    ax.set_ylim(-0.03, 1.03)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_profile(run: Run, path: Path, n: int = 8) -> Path:
    """Side view of a champion's torso and front-foot paths from n held-out starts over its
    own terrain (stairs, slope), the ground drawn from ``terrain.ground_height``."""
    matplotlib.use("Agg")

    an = run.engine("mjx")
    starts = rollout.run_starts(run.world, run.cfg, run.seed, "heldout")
    ev = an.evaluate(run.best_genome, jax.tree.map(lambda a: a[:n], starts))
    t = ev.trajectory
    xs = np.linspace(-0.3, run.cfg.world.goal_x + 0.4, 600)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    ax.fill_between(xs, terrain.ground_height(run.world, None, xs, np.zeros_like(xs)), -0.02, color="0.8")
    for i in range(n):
        a = t.active[i]
        ax.plot(t.pos[i][a, 0], t.pos[i][a, 2], lw=1, color=plt.cm.viridis(i / max(n - 1, 1)))
        ax.plot(t.foot_pos[i][a, 0, 0], t.foot_pos[i][a, 0, 2], lw=0.6, color="tab:red", alpha=0.5)
    ax.plot(run.world.goal[0], run.world.goal[2], "v", color="k", ms=8, label="goal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal")
    ax.set_title(
        f"{run.dir.parent.name}: torso (lines) and front-left foot (red), {n} held-out starts", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def highest_climb(judged: dict[str, Any]) -> tuple[str, float] | None:
    """(run, height): the highest step a run of the step kind climbs from >= ``GOAL`` of its
    held-out starts in both engines."""
    best = None
    for key, j in judged.items():
        if key.startswith(("stairs", "slope")):  # their heights are of their own kinds
            continue
        for r in j["heights"]:
            if r["mjx"] >= GOAL and r["native"] >= GOAL and (best is None or r["height"] > best[1]):
                best = (key, r["height"])
    return best


def climb_gif(out: Path, key: str, height: float, path: Path) -> Path:
    """A GIF of run ``key``'s champion climbing a step of ``height`` leg B from its first
    successful held-out start (the world compiled with that step)."""
    import dataclasses

    run = load(out / key)
    cfg = run.cfg.replace({"world.step_height_ratio": height, "rollout.random_terrain": False})
    w = world_mod.load(cfg.world)
    starts = rollout.run_starts(w, cfg, run.seed, "heldout")
    ev = engines.make(w, cfg, name="mjx", record=True).evaluate(run.best_genome, starts)
    ok = np.nonzero(ev.success)[0]
    i = int(ok[0]) if len(ok) else 0
    vcfg = dataclasses.replace(cfg.video, width=480, height=270)
    t = ev.trajectory
    return video.episode_video(w, t.qpos[i], path, cfg=vcfg, active=t.active[i])


def report(out: Path, judged: dict[str, Any], cases: list[Case], gif: bool = True) -> str:
    """Write ``out/terrain.md`` (the tables), ``out/terrain_heights.png``, the stairs' and
    the slope's side views and (``gif``) ``out/highest_climb.gif``; return the markdown."""
    out.mkdir(parents=True, exist_ok=True)
    parts = [
        "## Every case: the seeds that met its goal\n",
        case_table(out, judged, cases),
        "\n## Every champion on every step height (held-out success, MJX / native)\n",
        table(judged, cases),
    ]
    if any("inside" in j for j in judged.values()):
        parts += ["\n## The generalists on held-out drawn terrains\n", generalist_table(judged)]
    for key in sorted(judged):
        if key.split("/")[0] in ("h0.25", "generalist") or "curriculum" in key:
            parts += [f"\n## Where {key}'s failures fail\n", limits_table(judged, key)]
    if judged:
        plot_heights(judged, out / "terrain_heights.png")
        parts.append("\n![success against step height](terrain_heights.png)\n")
    for key in sorted(judged):
        if key.startswith(("stairs", "slope")):
            name = key.replace("/", "_") + ".png"
            plot_profile(load(out / key), out / name)
            parts.append(f"\n![{key}]({name})\n")
    best = highest_climb(judged)
    if best:
        parts.append(
            f"\nThe highest climb from >= {GOAL:.0%} in both engines: {best[0]} at {best[1]:g} x leg B.\n"
        )
        if gif:
            climb_gif(out, best[0], best[1], out / "highest_climb.gif")
            parts.append("\n![the highest climb](highest_climb.gif)\n")
    text = "".join(parts)
    (out / "terrain.md").write_text(text)
    return text
