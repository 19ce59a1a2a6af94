"""Reproduce the paper's result over many seeds: does the evolved creature climb the step
and reach the goal, seed after seed?

    python experiments/reproduce_paper.py --seeds 0-9 --out runs/reproduce
    python -m quadstep.reproduce ...   (the same; ``reproduce(cfg, seeds, out)`` from Python)

For each seed it trains with the given config (default: the package's default config),
exactly as ``python -m quadstep.train --seed N --out OUT/seedN`` would, then judges the
best genome from the seed's held-out starts (``success.heldout_starts``, from a key training
never uses) in MJX and
in native MuJoCo (float64 C engine, the same controller), finds the first generation
whose best-so-far genome already succeeded, and reads the climbing order of the legs
from the feet's first contacts with the step's top.  It writes

  OUT/results.csv, OUT/results.md   one row per seed (see COLUMNS)
  OUT/fig2_paths.png                every seed's best path from above, one picture
  OUT/fig3_joint2.png               joint-2 angles, front vs hind legs, of the best seed
  OUT/seedN/                        each seed's run directory

A killed reproduction is continued by re-running the same command: a seed's training is
skipped when OUT/seedN already holds a finished run of the same config and seed, extended
when that run has fewer generations, and resumed when it holds that seed's unfinished
run (``--resume``, and ``--generations`` for a longer setting: bit for bit the result
of training it in one go).  A run of another config or seed, or files that are not a run,
are refused before any seed is trained; ``--force`` retrains.  A seed's wall time adds its
parts (``train_seed``).
"""

from __future__ import annotations

import csv
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from quadstep import atomic
from quadstep import config as config_mod
from quadstep import constants as C
from quadstep.errors import Interrupted, QuadstepError, RunError
from quadstep.runs import checkpoint, progress, rundir, sweeping, training
from quadstep.runs.judgement import COLUMNS, WALL, fmt, fmt_share, judge, recorded_wall
from quadstep.runs.run import load
from quadstep.viz import plots

if TYPE_CHECKING:
    from quadstep.config import Config
    from quadstep.engines.base import Evaluation
    from quadstep.model.world import World


MAX_SEEDS = 100_000
"""The most seeds one command takes (a run each: far more than a machine trains)."""


def parse_seeds(text: str) -> list[int]:
    """'0-9' -> 0..9, '1,4,7' -> [1, 4, 7]; RunError for anything else, for a seed outside
    0..2**32 - 1, and for more than ``MAX_SEEDS`` seeds (checked before the list is built)."""
    parts: list[tuple[int, int]] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                parts.append((int(a), int(b)))
            elif part:
                parts.append((int(part), int(part)))
    except ValueError:
        parts = []
    if not parts or any(a > b for a, b in parts):
        raise RunError(f"seeds={text!r}: give e.g. 0-9 or 1,4,7")
    if any(a < 0 or b > C.SEED_MAX for a, b in parts):
        raise RunError(f"seeds={text!r}: a seed is an integer from 0 to {C.SEED_MAX} (2**32 - 1)")
    n = sum(b - a + 1 for a, b in parts)
    if n > MAX_SEEDS:
        raise RunError(f"seeds={text!r}: {n} seeds, a run each; give at most {MAX_SEEDS}")
    return [s for a, b in parts for s in range(a, b + 1)]


PLANS = ("train", "keep", "extend", "resume")
"""What ``plan_seed`` may say to do with a seed's directory."""


def plan_seed(cfg: Config, seed: int, run_dir: str | Path, force: bool = False) -> str:
    """What to do with seed ``seed``'s directory, before any seed is trained (``PLANS``):

      "train"   nothing there (or only a run.json: a run killed before it wrote its
                config), or ``force`` (a run there is replaced; other files are left)
      "keep"    a finished run of this config and seed
      "extend"  a finished run of this config and seed with fewer generations
      "resume"  an unfinished run (config.json and run.json, not finished) of this config
                and seed: it continues from its newest checkpoint, bit for bit, and is
                extended (or shortened) to cfg's ga.generations on the way

    Raises RunError, naming what to do (``force=True`` retrains, or move it), when the
    directory holds a run of another seed or another config, a finished run (or a
    checkpoint) past cfg's ga.generations, files that are not a run, or an unreadable
    config.json or run.json; and, even with ``force``, when it is not a directory.
    """
    d = Path(run_dir)
    if d.exists() and not d.is_dir():
        raise RunError(f"seed {seed}: {d} exists and is not a directory; move it, or choose another out=")
    if force or not d.is_dir():
        return "train"
    retrain = f"pass force=True to retrain seed {seed} there, or move it away"
    if not (d / rundir.CONFIG).is_file():
        others = sorted(
            p.name for p in d.iterdir() if p.name != rundir.RUN and not atomic.is_temporary(p.name)
        )
        if others:
            shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
            raise RunError(
                f"seed {seed}: {d} holds files but no run (no {rundir.CONFIG}; it has {shown}); {retrain}"
            )
        return "train"  # empty, or a run.json alone: killed before the run began
    try:
        have = config_mod.to_dict(config_mod.load_saved(d / rundir.CONFIG))
    except (QuadstepError, AttributeError, TypeError) as e:  # a non-object JSON: AttributeError
        raise RunError(f"seed {seed}: {d}/{rundir.CONFIG} is unreadable ({e}); {retrain}") from None
    if not (d / rundir.RUN).is_file():
        raise RunError(f"seed {seed}: {d} holds a {rundir.CONFIG} but no {rundir.RUN}, so no run; {retrain}")
    try:
        meta = rundir.read_meta(d)
    except RunError:
        raise RunError(f"seed {seed}: {d}/{rundir.RUN} is unreadable (no seed in it); {retrain}") from None
    if int(meta["seed"]) != seed:
        raise RunError(
            f"seed {seed}: {d} holds a run of seed {int(meta['seed'])}, not of seed {seed}; move it (to "
            f"seed{int(meta['seed'])} beside it, if that is free), or pass force=True to retrain seed {seed} "
            "there (the run in it is then lost)"
        )
    finished = bool(meta.get("finished"))
    want = config_mod.to_dict(cfg)
    diff = config_mod.diff(have, want, ignore=config_mod.EXTENSIBLE)
    if diff:
        raise RunError(
            f"seed {seed}: {d} holds {'a' if finished else 'an unfinished'} run of another config "
            f"(run != asked): {'; '.join(diff[:4])}; {retrain}, or choose another out="
        )
    g_have, g_want = have["ga"]["generations"], want["ga"]["generations"]
    if not finished:
        ckpts = checkpoint.listing(d)
        if ckpts and ckpts[0][0] > g_want:
            raise RunError(
                f"seed {seed}: {d} holds an unfinished run already at generation {ckpts[0][0]}, past the "
                f"{g_want} asked; {retrain}, or choose another out="
            )
        return "resume"
    if g_have > g_want:
        raise RunError(
            f"seed {seed}: {d} ran {g_have} generations, more than the {g_want} asked; {retrain}, "
            "or choose another out="
        )
    return "extend" if g_have < g_want else "keep"


def train_seed(cfg: Config, seed: int, run_dir: Path, n_devices: int | None, plan: str) -> float | None:
    """Train, extend or resume one seed as ``plan_seed`` planned; the wall seconds its run
    has taken in all, also written to wall.json (None when kept).

    An extended or resumed run continues from its newest checkpoint (``resume=True``): bit
    for bit the run that was started with this config.  Its wall time adds this part's
    seconds to those recorded before (``recorded_wall``): wall.json's, or run.json's
    compile_s + run_s for a seed dir without one.  A part that was stopped by SIGINT or
    SIGTERM (``Interrupted``) records its seconds in wall.json as it stops; a part that
    was killed outright (SIGKILL, a crash) recorded nothing, so its seconds are lost and
    the wall time of a seed resumed after that is a lower bound (run.json's compile_s is
    the last finished part's)."""
    if plan not in PLANS:
        raise RunError(f"plan={plan!r}: choose one of {', '.join(PLANS)}")
    if plan == "keep":
        print(f"seed {seed}: {run_dir} already holds this finished run; keeping it (force=True retrains)")
        return None
    before = 0.0 if plan == "train" else recorded_wall(run_dir)
    if plan == "resume":
        print(f"seed {seed}: {run_dir} holds this seed's unfinished run; resuming it")
    t0 = time.perf_counter()

    def record() -> float:
        wall = before + time.perf_counter() - t0
        atomic.atomic_write_json(run_dir / WALL, {"wall_s": round(wall, 1)})
        return wall

    try:
        training.train(
            cfg,
            seed,
            run_dir,
            overwrite=plan == "train",
            resume=plan != "train",
            video=False,
            n_devices=n_devices,
            log=progress.Reporter(mode="lines"),
            argv=[sys.executable, *sys.argv],
        )
    except Interrupted:
        record()  # the part ran up to a checkpoint: a re-run resumes it and adds on
        raise
    return record()


def sweep_seeds(
    cfg: Config, seeds: Sequence[int], out: Path, plans: dict[int, str], n_devices: int | None
) -> None:
    """Train, extend or resume the seeds ``plan_seed`` planned as sweeps (``quadstep.sweep``: the
    runs of a sweep are one compiled program): one of the unfinished runs (resumed, bit for bit),
    then one of the new ones.  Each seed's wall.json gets its sweep's seconds (shared by every
    run in it: not the seed's own cost) added to what it had recorded."""
    for seed in seeds:
        if plans[seed] == "keep":
            print(f"seed {seed}: {out / f'seed{seed}'} already holds this finished run; keeping it")
    for resume, group in ((True, [s for s in seeds if plans[s] in ("resume", "extend")]),
                          (False, [s for s in seeds if plans[s] == "train"])):  # fmt: skip
        if not group:
            continue
        dirs = [out / f"seed{s}" for s in group]
        before = [recorded_wall(d) if resume else 0.0 for d in dirs]
        t0 = time.perf_counter()

        def record(dirs=dirs, before=before, t0=t0) -> None:
            for d, b in zip(dirs, before, strict=True):
                if d.is_dir():
                    atomic.atomic_write_json(d / WALL, {"wall_s": round(b + time.perf_counter() - t0, 1)})

        try:
            sweeping.sweep(
                cfg, group, dirs, resume=resume, overwrite=not resume, video=False, n_devices=n_devices,
                log=progress.Reporter(mode="lines"), argv=[sys.executable, *sys.argv],
            )  # fmt: skip
        except Interrupted:
            record()
            raise
        record()


def write_table(rows: Sequence[dict[str, Any]], out: Path, cfg: Config) -> None:
    """results.csv and results.md in out: one row per seed; the criterion is cfg.success's."""
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[c for c, _ in COLUMNS])
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c) for c, _ in COLUMNS})
    heads = [f"≥ {cfg.success.rate:.0%}" if c == "succeeded" else h for c, h in COLUMNS]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(COLUMNS)]
    shares = ("success_mjx", "success_native", "robust_mjx", "robust_native", "paper_order_share")
    for r in rows:
        cells = [fmt_share(r.get(c)) if c in shares else fmt(r.get(c)) for c, _ in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    n_ok = sum(bool(r["succeeded"]) for r in rows)
    firsts = [r["first_success_generation"] for r in rows if r["first_success_generation"] is not None]
    walls = [r["wall_s"] for r in rows if r.get("wall_s") is not None]
    stops = [r["time_to_success_s"] for r in rows if r.get("time_to_success_s") is not None]
    lines += [
        "",
        f"**{n_ok} of {len(rows)} seeds succeed** (≥ {cfg.success.rate:.0%} of {cfg.success.heldout_starts} "
        "held-out starts reach the goal over the step, upright).",
        f"Median wall time per seed: {np.median(walls):.0f} s; "
        + (f"median first-success generation: {np.median(firsts):.0f}." if firsts else "no seed succeeded."),
    ]
    robust = [r for r in rows if r.get("robust_mjx") is not None]
    if robust:
        both = sum(min(r["robust_mjx"], r["robust_native"]) >= cfg.success.rate for r in robust)
        lines.append(
            f"On the larger held-out set ({cfg.success.robust_starts} starts of their own): {both} of "
            f"{len(robust)} succeed in both engines; worst {min(min(r['robust_mjx'], r['robust_native']) for r in robust):.1%}."
        )
    if stops:
        lines.append(
            f"{len(stops)} of {len(rows)} runs stopped at a validated success (ga.until_success): median "
            f"{np.median(stops):.0f} s, slowest {max(stops):.0f} s from the start of their training."
        )
    (out / "results.md").write_text("\n".join(lines) + "\n")


def write_figures(
    rows: Sequence[dict[str, Any]], helds: dict[int, Evaluation], worlds: dict[int, World], out: Path
) -> None:
    """fig2_paths.png (every seed's best path from above) and fig3_joint2.png (the best seed's)."""
    matplotlib.use("Agg")

    seeds = [r["seed"] for r in rows]
    world = worlds[seeds[0]]
    fig, ax = plt.subplots(figsize=(8, 5))
    plots.draw_world(ax, world)
    for k, r in enumerate(rows):
        held = helds[r["seed"]]
        ok = held.success
        i = int(np.argmax(ok)) if ok.any() else 0
        act = held.trajectory.active[i]
        p = held.trajectory.pos[i][act] if act.any() else held.trajectory.pos[i][:1]
        color = plt.cm.tab10(k % 10)
        ax.plot(p[:, 0], p[:, 1], color=color, lw=1.4, label=f"seed {r['seed']} ({r['success_mjx']:.0%})")
        ax.plot(p[-1, 0], p[-1, 1], "o", color=color, ms=3)
    ax.set_xlim(-0.3, world.cfg.goal_x + 0.5)
    ax.set_ylim(-0.6, 0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m), toward the goal")
    ax.set_ylabel("y (m)")
    ax.set_title("Best individual of each seed, held-out start, seen from above (cf. paper Fig. 2)")
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig2_paths.png", dpi=130)
    plt.close(fig)

    best = max(rows, key=lambda r: (r["success_mjx"], r["best_fitness"]))
    held = helds[best["seed"]]
    ok = held.success
    i = int(np.argmax(ok)) if ok.any() else 0
    plots.joint2_angles(
        held.trajectory.qpos_joints[i], held.trajectory.active[i], out / "fig3_joint2.png", world.cfg.timestep
    )


def reproduce(
    cfg: Config,
    seeds: Sequence[int],
    out: str | Path,
    *,
    force: bool = False,
    native: bool = True,
    n_devices: int | None = None,
    table_only: bool = False,
    sweep: bool = False,
    log: Any = print,
) -> list[dict[str, Any]]:
    """Train (or keep, extend or resume: ``plan_seed``) every seed's run in OUT/seedN, judge
    each, write the table and the figures in out; return the table's rows.

    Every seed is planned before any is trained: RunError before any training if a seed's
    directory holds a run of another config or seed, or something that is not a usable
    run (``plan_seed``).  ``sweep``: train the seeds as one compiled program (``sweep_seeds``),
    the same runs, bit for bit, with the native engine.  With ``table_only`` nothing is trained and a finished run of
    another seed is refused before any is judged.  RunError if no seed has a finished run."""
    out = Path(out)
    if table_only:
        for seed in seeds:
            d = out / f"seed{seed}"
            if rundir.is_finished(d) and (other := int(rundir.read_meta(d)["seed"])) != seed:
                raise RunError(
                    f"seed {seed}: {d} holds a run of seed {other}, not of seed {seed}; move it (to "
                    f"seed{other}, if that is free), or retrain seed {seed} there with force=True"
                )
    else:
        plans = {seed: plan_seed(cfg, seed, out / f"seed{seed}", force) for seed in seeds}
        out.mkdir(parents=True, exist_ok=True)
        config_mod.save(cfg, out / rundir.CONFIG)  # the config the seeds were trained with
        if sweep:
            sweep_seeds(cfg, seeds, out, plans, n_devices)
        for seed in seeds if not sweep else ():
            train_seed(cfg, seed, out / f"seed{seed}", n_devices, plans[seed])
    rows, helds, worlds = [], {}, {}
    for seed in seeds:
        d = out / f"seed{seed}"
        if not rundir.is_finished(d):
            log(f"seed {seed}: no finished run in {d}; left out of the table")
            continue
        run = load(d)
        row, helds[seed] = judge(run, native)
        worlds[seed] = run.world
        rows.append(row)
        log(
            f"seed {seed}: success {row['success_mjx']:.0%} (native {fmt(row['success_native'])}), "
            f"first success at generation {fmt(row['first_success_generation'])}, wall {fmt(row['wall_s'])} s"
        )
    if not rows:
        raise RunError(f"no finished seed to tabulate in {out}")
    write_table(rows, out, cfg)
    write_figures(rows, helds, worlds, out)
    return rows
