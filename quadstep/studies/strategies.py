"""The strategy study: which evolution strategy (and setting) gets every seed to a gait soonest.

Every run of the study is ``python -m quadstep.train`` with ``ga.until_success`` on, one
subprocess each (its clock starts with the command, compile and imports included; the
persistent compilation cache is the user's, warm after an arm's first run), and the same
budget of env-steps (``BUDGET``: the default config's 180 generations of 64 genomes x 4
starts x 1,500 steps), so an arm's ``ga.generations`` is that budget over its own
population x starts x steps.  A run's outcome:

  succeeded        its champion (best.npz) succeeds from >= ``success.rate`` of the
                   held-out starts (summary.json; the MJX judgement, as every run)
  time_to_success  the run's time_to_success_s when it stopped at a validation success
                   and then passed the held-out judgement; the elapsed_s of its last
                   generation when it ran to its budget and passed; none (censored) when
                   it failed (both from the command's start, before the final judgement)
  false_stop       stopped at a validation success that the held-out starts refused
  env_steps        the training env-steps it ran (its generations x population x starts x
                   steps): to success when it succeeded, a measure no machine changes

Layout under ``out``: ``<arm>/config.json`` (the arm's resolved config), ``<arm>/seed<N>/``
(a run directory, and ``outcome.json``: the figures above, the native-MuJoCo held-out
success, the machine); ``search/<arm>-<i>/...`` the same for the parameter search.  A
finished run is kept; an unfinished one is trained again from scratch (its clock must start
with it).  ``export`` copies the small files (the record) elsewhere, to keep in git.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from quadstep import config as config_mod
from quadstep.errors import RunError
from quadstep.model import rollout
from quadstep.runs import rundir
from quadstep.runs.run import load

if TYPE_CHECKING:
    from quadstep.config import Config

BUDGET = 180 * 64 * 4 * 1500
"""Env-steps a run may take: the default config's (180 generations, 64 x 4 episodes of 1,500
steps; the same as the 90 generations of 128 of the default before 18 December)."""

P128 = {"ga.population": 128}
"""The population of every arm measured before the default became 64 genomes (18 December
2026): pinned, so that each arm stays the setting its records ran (``<arm>/config.json``)."""

MEASURED_BEFORE = {"ga.check_first_starts": 0}
"""What every arm but ``default`` was measured with before the check became staged: every
validation start at once.  Each arm but ``default`` keeps it (``arm_config``; an arm's own
updates come after, as check_first_8's).  (Those arms' records were also made with the
native engine's controller in NumPy, which no longer exists: a re-run of one is its setting
on today's native engine.)"""

OUTCOME = "outcome.json"


@dataclass(frozen=True)
class Arm:
    """A strategy and its setting: dotted config updates over a base config.

    name: the arm's directory.  about: one line for the table.  updates: dotted keys
    (``Config.replace``).  base: a JSON config (relative to the repository) to start from
    (default: the package's default).  search: settings (dotted updates over ``updates``)
    that the parameter search tries; the study uses the best (``choose``).
    """

    name: str
    about: str
    updates: dict[str, Any] = field(default_factory=dict)
    base: str | None = None
    search: tuple[dict[str, Any], ...] = ()


ARMS = (
    Arm(
        "default",
        "quadstep's default: the averaging GA (elites ranked by the mean of all their scores), "
        "64 genomes, 8 elites, worst of 4 starts, validation choice",
    ),
    Arm(
        "population_128",
        "the default until 18 December 2026: the averaging GA with 128 genomes a generation "
        "(90 generations a budget); the records of that time call it default",
        P128,
    ),
    Arm(
        "elitist",
        "the default until 17 December 2026: the elitist GA, its elites ranked by their newest "
        "score, 128 genomes",
        {**P128, "ga.strategy": "elitist_ga"},
    ),
    Arm(
        "strict_stop",
        "population_128, stopping at 29 of 32 validation and then 87 of 96 confirmation starts "
        "(a false stop at most 1.1 % a check, binomially, against 4.2 %)",
        {**P128, "ga.stop_rate": 0.9, "ga.confirm_starts": 96},
    ),
    Arm(
        "candidates_16",
        "population_128, its stop's check choosing from 16 of the last generation, not 8 "
        "(its unseen seeds sat at 26-27 of 32 for 30-65 generations)",
        {**P128, "ga.champion_candidates": 16},
    ),
    Arm(
        "population_64",
        "population_128 with 64 genomes a generation (twice the generations a budget): the "
        "arm that chose the default of 18 December, now the same config",
        {"ga.population": 64},
    ),
    Arm(
        "population_64_call_10",
        "population_64, its stop checked every 10 generations, not 5 (the default's check "
        "per env-step: population_64's check cost 19-21 % of its runs, the default's 9-11 %)",
        {"ga.population": 64, "ga.generations_per_call": 10},
    ),
    Arm(
        "population_32",
        "the default with 32 genomes a generation (twice its generations a budget), its stop "
        "checked every 10 generations: the same env-steps between checks as the default's 5",
        {"ga.population": 32, "ga.generations_per_call": 10},
    ),
    Arm(
        "check_first_8",
        "population_64, its check running the candidates from the first 8 validation starts "
        "and from the other 24 only those that can still pass (ga.check_first_starts=8, "
        "today's default)",
        {"ga.population": 64, "ga.check_first_starts": 8},
    ),
    Arm(
        "paper_plain",
        "the paper's plain GA: evosax SimpleGA (no elites), 1 start, mean fitness",
        {"ga.champion_starts": 32},  # the stop needs validation starts; the GA is the paper's
        base="experiments/paper_plain.json",
    ),
    Arm(
        "no_elites",
        "ablation: the elitist GA without elites (ga.elites=0)",
        {**P128, "ga.strategy": "elitist_ga", "ga.elites": 0},
    ),
    Arm(
        "mean_of_4",
        "ablation: the elitist GA scored by the mean of its 4 starts, not the worst",
        {**P128, "ga.strategy": "elitist_ga", "rollout.aggregate": "mean"},
    ),
    Arm(
        "one_start",
        "ablation: the elitist GA scored from 1 start a generation (4 x the generations)",
        {**P128, "ga.strategy": "elitist_ga", "rollout.n_starts": 1},
    ),
    Arm(
        "worst_of_8",
        "the elitist GA scored from the worst of 8 starts, 64 genomes (the same episodes a generation)",
        {"ga.strategy": "elitist_ga", "rollout.n_starts": 8, "ga.population": 64},
    ),
    Arm(
        "cma_es",
        "CMA-ES (evosax), worst of 4 starts",
        {**P128, "ga.strategy": "cma_es"},
        search=({"ga.mutation_std": 0.03}, {"ga.mutation_std": 0.1}),
    ),
    Arm(
        "sep_cma_es",
        "Sep-CMA-ES (evosax), worst of 4 starts",
        {**P128, "ga.strategy": "sep_cma_es"},
        search=({"ga.mutation_std": 0.03}, {"ga.mutation_std": 0.1}),
    ),
    Arm(
        "open_es",
        "OpenAI-ES (evosax) with optax Adam, worst of 4 starts",
        {**P128, "ga.strategy": "open_es"},
        search=(
            {"ga.mutation_std": 0.05, "ga.learning_rate": 0.01},
            {"ga.mutation_std": 0.05, "ga.learning_rate": 0.03},
        ),
    ),
    Arm(
        "snes",
        "SNES (evosax), worst of 4 starts",
        {**P128, "ga.strategy": "snes"},
        search=({"ga.mutation_std": 0.05}, {"ga.mutation_std": 0.15}),
    ),
    Arm(
        "pgpe",
        "PGPE (evosax) with ClipUp, worst of 4 starts",
        {**P128, "ga.strategy": "pgpe"},
        search=(
            {"ga.mutation_std": 0.05, "ga.learning_rate": 0.01},
            {"ga.mutation_std": 0.1, "ga.learning_rate": 0.02},
        ),
    ),
)
"""The study's arms, in the table's order: the default, the default before it (128 genomes),
the GA before that, a stricter stop, two levers on the time of population_128 (more check
candidates, a smaller population: the one adopted), the paper's plain GA, one ablation
per change of ours that keeps the stop (the champion's validation choice cannot be
ablated while the stop uses the same validation starts), and evosax's strategies.  check_first_8
is a cheaper check of the default, population_32 a smaller population still.  Every arm but
the default, population_64 (now the same config), population_32, check_first_8 and
paper_plain (its own JSON) keeps the 128 genomes it was measured with (``P128``); worst_of_8
had 64 already."""


def arm(name: str) -> Arm:
    """The arm called name (RunError naming the arms)."""
    for a in ARMS:
        if a.name == name:
            return a
    raise RunError(f"unknown arm {name!r}; the arms: {', '.join(a.name for a in ARMS)}")


def arm_config(a: Arm, setting: dict[str, Any] | None = None, budget: int = BUDGET) -> Config:
    """The arm's config (with ``setting`` over its updates), until_success on, and as many
    generations as ``budget`` env-steps buy at its population x starts x steps; every arm
    but the default with the engine settings it was measured with (``MEASURED_BEFORE``)."""
    root = Path(__file__).resolve().parents[2]
    cfg = config_mod.load(root / a.base) if a.base else config_mod.default_config()
    pinned = {} if a.name == "default" else MEASURED_BEFORE
    cfg = cfg.replace({**pinned, **a.updates, **(setting or {}), "ga.until_success": True})
    cfg = cfg.replace(**{"ga.generations": max(1, budget // rollout.env_steps_per_generation(cfg))})
    config_mod.validate(cfg)
    return cfg


def train_one(cfg: Config, seed: int, run_dir: Path, log=print, init: Path | None = None) -> dict[str, Any]:
    """Train (or keep) one run of the study and return its outcome (``outcome``); ``init``:
    a run to warm-start from (``--init-from``)."""
    run_dir = Path(run_dir)
    cfg_file = run_dir.parent / "config.json"
    # before a finished run is kept: an arm whose setting changed (the default of 18
    # December) must not count the old setting's runs as its own
    if cfg_file.is_file() and config_mod.to_dict(config_mod.load_saved(cfg_file)) != config_mod.to_dict(cfg):
        raise RunError(
            f"{cfg_file} holds another config than arm {run_dir.parent.name}'s today; "
            f"move {run_dir.parent} away (or name another --out)"
        )
    if (run_dir / OUTCOME).is_file():
        return json.loads((run_dir / OUTCOME).read_text())
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    config_mod.save(cfg, cfg_file)
    cmd = [sys.executable, "-m", "quadstep.train", "--config", str(cfg_file), "--seed", str(seed),
           "--out", str(run_dir), "--overwrite", "--no-video", "--no-plots", "-q"]  # fmt: skip
    if init is not None:
        cmd += ["--init-from", str(init)]
    t0 = time.time()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.time() - t0
    if p.returncode != 0:
        raise RunError(f"{' '.join(cmd)} failed (exit {p.returncode}): {p.stderr.strip()[-400:]}")
    out = outcome(run_dir, wall)
    (run_dir / OUTCOME).write_text(json.dumps(out, indent=2) + "\n")
    verdict = {
        (True, True): "succeeded in both engines",
        (True, False): "succeeded in MJX only",
        (False, True): "succeeded natively only",
        (False, False): "failed",
    }[out["succeeded"], out["succeeded_native"]]
    log(
        f"{run_dir}: {verdict}"
        f"{f' in {out["time_to_success_s"]:.0f} s' if out['time_to_success_s'] else ''} "
        f"(held-out {out['heldout_mjx']:.0%} MJX, {out['heldout_native']:.0%} native; wall {wall:.0f} s)"
    )
    return out


def outcome(run_dir: Path, wall_s: float) -> dict[str, Any]:
    """A finished run's figures: held-out success (MJX from summary.json, native MuJoCo
    re-run here), the stop, the time to success (module docstring), best fitness."""
    run = load(run_dir)
    s = rundir.read_summary(run_dir)
    native_rate = float(run.heldout("native").success.mean())
    ok = bool(s["heldout"]["succeeded"])
    stop = s.get("until_success", {})
    t = stop.get("time_to_success_s") if stop.get("stopped") else run.metrics[-1]["elapsed_s"]
    generations = int(run.meta.get("generations_run", len(run.metrics)))
    return {
        "seed": run.seed,
        "succeeded": ok,
        "heldout_mjx": float(s["heldout"]["success_rate"]),
        "heldout_native": native_rate,
        "succeeded_native": native_rate >= run.cfg.success.rate,
        "stopped": bool(stop.get("stopped")),
        "false_stop": bool(stop.get("stopped")) and not ok,
        "time_to_success_s": float(t) if ok else None,
        "generations_run": generations,
        "env_steps": generations * rollout.env_steps_per_generation(run.cfg),
        "best_fitness": float(s["best_fitness"]),
        "wall_s": round(wall_s, 2),
        "started": run.meta.get("started"),
        "machine": run.meta.get("machine"),
    }


def summarise(outcomes: Sequence[dict[str, Any]], rng_seed: int = 0) -> dict[str, Any]:
    """An arm's figures over its seeds: success rates, the time to success (median and
    quartiles over seeds, a failed seed counting as never; a bootstrap 95 % interval of
    the median from 10,000 resamples of the seeds), false stops, best fitness."""
    n = len(outcomes)
    times = np.array(
        [o["time_to_success_s"] if o["time_to_success_s"] is not None else np.inf for o in outcomes]
    )
    rng = np.random.default_rng(rng_seed)
    boot = _quantile(rng.choice(times, (10_000, n)), 0.5, axis=1) if n else np.array([np.inf])
    q = lambda a, p: float(_quantile(a, p)) if n else float("inf")  # noqa: E731
    # a record transcribed from a table that did not show it has no best fitness (``export``)
    fit = [o["best_fitness"] for o in outcomes if o.get("best_fitness") is not None]
    # the env-steps to success: what a faster or slower machine does not change
    steps = np.array([o["env_steps"] if o["time_to_success_s"] is not None else np.inf for o in outcomes])
    return {
        "seeds": n,
        "successes": int(sum(o["succeeded"] for o in outcomes)),
        "successes_native": int(sum(o["succeeded_native"] for o in outcomes)),
        "false_stops": int(sum(o["false_stop"] for o in outcomes)),
        "median_s": q(times, 0.5),
        "q25_s": q(times, 0.25),
        "q75_s": q(times, 0.75),
        "median_ci95_s": (float(_quantile(boot, 0.025)), float(_quantile(boot, 0.975))),
        "worst_s": float(times.max()) if n else float("inf"),
        "median_env_steps": q(steps, 0.5),
        "median_best_fitness": float(np.median(fit)) if fit else float("nan"),
    }


def _quantile(a: np.ndarray, p: float, axis: int | None = None) -> np.ndarray:
    """np.quantile where +inf (never) is a value: a quantile that falls beyond the finite
    values, or between one and a never, is never."""
    big = 1e300
    finite_max = np.max(np.where(np.isfinite(a), a, -np.inf), axis=axis)
    r = np.quantile(np.where(np.isfinite(a), a, big), p, axis=axis)
    return np.where(r > finite_max, np.inf, r)


def search_score(outcomes: Sequence[dict[str, Any]]) -> tuple[float, float, float]:
    """How the parameter search ranks a setting, as a tuple to maximise: successes, then
    the median time to success (fewer seconds better), then the median best fitness (what
    tells settings apart when none succeeds within a short budget)."""
    s = summarise(outcomes)
    return (s["successes"], -s["median_s"], s["median_best_fitness"])


def run_arm(
    a: Arm, seeds: Sequence[int], out: Path, setting: dict[str, Any] | None = None, budget: int = BUDGET,
    log=print,
) -> list[dict[str, Any]]:  # fmt: skip
    """Train (or keep) the arm's run of every seed under ``out`` (``out/seed<N>``); their outcomes."""
    cfg = arm_config(a, setting, budget)
    return [train_one(cfg, s, Path(out) / f"seed{s}", log) for s in seeds]


SEARCH = "search"


def search(arms: Sequence[Arm], seeds: Sequence[int], out: Path, budget: int, log=print) -> dict[str, Any]:
    """The parameter search: every setting of each arm (``Arm.search``) on ``seeds`` with
    ``budget`` env-steps a run; the best by ``search_score`` is the arm's chosen setting.
    Writes and returns ``out/search/search.json``: per arm its settings, their figures
    and the chosen index."""
    path = Path(out) / SEARCH / "search.json"
    found = json.loads(path.read_text()) if path.is_file() else {}
    for a in arms:
        if not a.search:
            continue
        rows = []
        for i, setting in enumerate(a.search):
            outs = run_arm(a, seeds, Path(out) / SEARCH / f"{a.name}-{i}", setting, budget, log)
            rows.append({"setting": setting, "score": list(search_score(outs)), **summarise(outs)})
        best = max(range(len(rows)), key=lambda i: tuple(rows[i]["score"]))
        found[a.name] = {"seeds": list(seeds), "budget": budget, "settings": rows, "chosen": best}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(found, indent=2) + "\n")
    return found


def chosen_setting(out: Path, a: Arm) -> dict[str, Any]:
    """The setting the search chose for the arm ({} for an arm without a search); RunError
    when its search has not run (run it with --search first)."""
    if not a.search:
        return {}
    path = Path(out) / SEARCH / "search.json"
    found = json.loads(path.read_text()) if path.is_file() else {}
    if a.name not in found:
        raise RunError(f"arm {a.name}: no parameter search in {path}; run the study with --search first")
    return found[a.name]["settings"][found[a.name]["chosen"]]["setting"]


def outcomes(out: Path, a: Arm) -> list[dict[str, Any]]:
    """The finished runs' outcomes of an arm under out (seed order)."""
    files = sorted((Path(out) / a.name).glob(f"seed*/{OUTCOME}"), key=lambda p: int(p.parent.name[4:]))
    return [json.loads(f.read_text()) for f in files]


def export(out: Path, dest: Path) -> list[Path]:
    """Copy the study's record (its search.json, every arm's config.json and every finished
    run's outcome.json: a few kB, where the run directories are hundreds of MB) from out to
    dest, in the same layout, so that ``report(dest, ...)`` rebuilds the table and the plot
    and a repository can keep them; the files written.  A record already in dest is
    replaced by out's; dest's others are kept."""
    out, dest = Path(out), Path(dest)
    if out.resolve() == dest.resolve():
        raise RunError(f"export: {dest} is the study's own directory; name another")
    files = [out / SEARCH / "search.json", *out.glob("*/config.json"), *out.glob(f"*/seed*/{OUTCOME}")]
    written = []
    for f in filter(Path.is_file, files):
        to = dest / f.relative_to(out)
        to.parent.mkdir(parents=True, exist_ok=True)
        to.write_bytes(f.read_bytes())
        written.append(to)
    return written


def _s(v: float, fmt: str = ".0f") -> str:
    return "never" if not np.isfinite(v) else f"{v:{fmt}}"


def _fit(v: float) -> str:
    return "n/a" if np.isnan(v) else f"{v:.0f}"


def all_outcomes(out: Path, arms: Sequence[Arm]) -> dict[str, list[dict[str, Any]]]:
    """Every arm's finished outcomes under out, by arm name (read once, for the table, the
    plot and the summary)."""
    return {a.name: outcomes(out, a) for a in arms}


def table(out: Path, arms: Sequence[Arm], runs: Mapping[str, list[dict[str, Any]]] | None = None) -> str:
    """The study's table (markdown): one row per arm with finished runs; runs as
    `all_outcomes` gives it (read from out when None)."""
    runs = all_outcomes(out, arms) if runs is None else runs
    lines = [
        "| arm | setting | seeds | success (MJX) | success (native) | false stops | time to success, "
        "median [95 % CI] (s) | quartiles (s) | worst (s) | env-steps to success, median (M) | "
        "best fitness (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    mixed = False
    for a in arms:
        outs = runs[a.name]
        if not outs:
            continue
        s = summarise(outs)
        cpus = {(o.get("machine") or {}).get("cpu") for o in outs}
        mixed |= len(cpus) > 1
        try:
            setting = {**a.updates, **chosen_setting(out, a)}
        except RunError:
            setting = a.updates
        # an arm's base config is its setting when it changes nothing over it (paper_plain)
        shown = ", ".join(f"{k}={v}" for k, v in setting.items() if k != "ga.champion_starts")
        shown = shown or (f"`{a.base}`" if a.base else "defaults")
        lo, hi = s["median_ci95_s"]
        lines.append(
            f"| {a.name}{' *' if len(cpus) > 1 else ''} | {shown} | {s['seeds']} | {s['successes']}/{s['seeds']} | "
            f"{s['successes_native']}/{s['seeds']} | {s['false_stops']} | {_s(s['median_s'])} "
            f"[{_s(lo)}, {_s(hi)}] | {_s(s['q25_s'])}–{_s(s['q75_s'])} | {_s(s['worst_s'])} | "
            f"{_s(s['median_env_steps'] / 1e6, '.1f')} | "
            f"{_fit(s['median_best_fitness'])} |"
        )
    if mixed:
        lines.append(
            "\n\\* its runs ran on more than one CPU model (`machine` in outcome.json): its times "
            "do not compare, its env-steps do."
        )
    return "\n".join(lines) + "\n"


def search_table(out: Path) -> str:
    """The parameter search's table (markdown; "" before any search): per arm and setting,
    its seeds' successes, median time to success and median best fitness, the chosen one
    marked."""
    path = Path(out) / SEARCH / "search.json"
    if not path.is_file():
        return ""
    lines = [
        "| arm | setting | seeds | budget (env-steps) | successes | time to success, median (s) | "
        "best fitness (median) | chosen |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, found in json.loads(path.read_text()).items():
        for i, row in enumerate(found["settings"]):
            shown = ", ".join(f"{k}={v}" for k, v in row["setting"].items())
            lines.append(
                f"| {name} | {shown} | {','.join(map(str, found['seeds']))} | {found['budget'] / 1e6:.1f} M | "
                f"{row['successes']}/{row['seeds']} | {_s(row['median_s'])} | {row['median_best_fitness']:.0f} | "
                f"{'yes' if i == found['chosen'] else ''} |"
            )
    return "\n".join(lines) + "\n"


def plot(
    out: Path, arms: Sequence[Arm], path: Path, runs: Mapping[str, list[dict[str, Any]]] | None = None
) -> None:
    """Fraction of seeds with a successful gait against wall time, one curve per arm; runs as
    `all_outcomes` gives it (read from out when None)."""
    runs = all_outcomes(out, arms) if runs is None else runs

    matplotlib.use("Agg")

    fig, ax = plt.subplots(figsize=(7, 4.2))
    t_max = 60.0
    for a in arms:
        outs = runs[a.name]
        if not outs:
            continue
        t = np.sort([o["time_to_success_s"] for o in outs if o["time_to_success_s"] is not None])
        t_max = max(t_max, *(o.get("wall_s") or o["time_to_success_s"] or 0.0 for o in outs))
        frac = np.arange(1, len(t) + 1) / len(outs)
        ax.step(np.r_[0, t], np.r_[0, frac], where="post", label=f"{a.name} ({len(outs)} seeds)")
    ax.set_xlim(0, t_max * 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("wall time from the command's start (s, 2 CPU cores)")
    ax.set_ylabel("fraction of seeds with a successful gait")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # no curve before any arm has finished a run
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(out: Path, arms: Sequence[Arm]) -> str:
    """Write out/strategies.md (the table, and the search's) and out/strategies.png (the plot);
    the study's table."""
    out = Path(out)
    runs = all_outcomes(out, arms)
    text = table(out, arms, runs)
    found = search_table(out)
    (out / "strategies.md").write_text(text + (f"\nThe parameter search:\n\n{found}" if found else ""))
    plot(out, arms, out / "strategies.png", runs)
    summary = {name: summarise(outs) for name, outs in runs.items() if outs}
    (out / "strategies.json").write_text(json.dumps(summary, indent=2) + "\n")
    return text
