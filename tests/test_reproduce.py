"""experiments/reproduce_paper.py tabulates finished runs: the table, the figures, the columns."""

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def reproduced(tiny_run, cache_dir, tmp_path_factory):
    import os

    out = tmp_path_factory.mktemp("reproduce")
    (out / "seed3").symlink_to(tiny_run[0], target_is_directory=True)  # TINY_TRAIN's seed
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "reproduce_paper.py"), "--seeds", "3", "--out", str(out),
         "--table-only"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    return out, p


def test_writes_the_table_and_the_figures(reproduced):
    out, p = reproduced
    for name in ("results.csv", "results.md", "fig2_paths.png", "fig3_joint2.png"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 1 and rows[0]["seed"] == "3"
    row = rows[0]
    for col in ("success_mjx", "success_native", "median_final_distance_m", "best_fitness", "wall_s"):
        assert row[col] != "", col
    assert 0.0 <= float(row["success_mjx"]) <= 1.0
    assert 0.0 <= float(row["success_native"]) <= 1.0
    assert "seeds succeed" in (out / "results.md").read_text()


def test_a_missing_seed_is_left_out_and_said(tiny_run, cache_dir, tmp_path):
    import os

    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "reproduce_paper.py"), "--seeds", "5", "--out", str(tmp_path),
         "--table-only", "--no-native"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert p.returncode == 2
    assert "seed 5: no finished run" in p.stdout and "error: no finished seed" in p.stderr


@pytest.mark.parametrize("bad", ["", "a-b", "3-"])
def test_bad_seeds_are_refused(bad, tmp_path):
    from quadstep.studies import reproduction as reproduce

    with pytest.raises(ValueError):
        reproduce.parse_seeds(bad)


def test_a_finished_seed_is_kept_extended_or_refused_by_its_config(tiny_run):
    from quadstep import config
    from quadstep.errors import RunError
    from quadstep.studies import reproduction as reproduce

    run_dir = tiny_run[0]
    cfg = config.load(run_dir / "config.json")
    assert reproduce.plan_seed(cfg, 3, run_dir, force=False) == "keep"
    assert reproduce.plan_seed(cfg, 3, run_dir, force=True) == "train"
    longer = config.replace(cfg, {"ga.generations": cfg.ga.generations + 5})
    assert reproduce.plan_seed(longer, 3, run_dir, force=False) == "extend"
    shorter = config.replace(cfg, {"ga.generations": 1})
    with pytest.raises(RunError, match="more than the 1 asked"):
        reproduce.plan_seed(shorter, 3, run_dir, force=False)
    with pytest.raises(RunError, match=r"another config .*ga.population: 8 != 16"):
        reproduce.plan_seed(config.replace(cfg, {"ga.population": 16}), 3, run_dir, force=False)


def _seed_dir(tiny_run, tmp_path, name="seed3", finished=True, **meta):
    """A copy of the tiny run (seed 3, 3 generations, checkpoints at 2 and 3) in tmp_path/name,
    run.json edited: ``finished=False`` drops "finished", ``meta`` sets keys."""
    d = tmp_path / name
    shutil.copytree(tiny_run[0], d, ignore=shutil.ignore_patterns("eval-*", "*.mp4", "*.png"))
    run = json.loads((d / "run.json").read_text())
    if not finished:
        run.pop("finished")
    run.update(meta)
    (d / "run.json").write_text(json.dumps(run))
    return d


def test_an_unfinished_seed_is_resumed_when_its_config_and_seed_match(tiny_run, tmp_path):
    from quadstep import config
    from quadstep.errors import RunError
    from quadstep.studies import reproduction as reproduce

    d = _seed_dir(tiny_run, tmp_path, finished=False)
    cfg = config.load(d / "config.json")
    assert reproduce.plan_seed(cfg, 3, d) == "resume"
    assert reproduce.plan_seed(config.replace(cfg, {"ga.generations": 9}), 3, d) == "resume"  # and extend
    assert reproduce.plan_seed(cfg, 3, d, force=True) == "train"
    with pytest.raises(RunError, match="already at generation 3, past the 2 asked"):
        reproduce.plan_seed(config.replace(cfg, {"ga.generations": 2}), 3, d)  # newest checkpoint: 3
    with pytest.raises(RunError, match="unfinished run of another config .*ga.population"):
        reproduce.plan_seed(config.replace(cfg, {"ga.population": 16}), 3, d)


@pytest.mark.parametrize("finished", [True, False])
def test_a_run_of_another_seed_is_refused_naming_both(tiny_run, tmp_path, finished):
    from quadstep import config
    from quadstep.cli import reproduce as cli
    from quadstep.errors import RunError, cli_message
    from quadstep.studies import reproduction as reproduce

    d = _seed_dir(tiny_run, tmp_path, finished=finished, seed=5)
    cfg = config.load(d / "config.json")
    with pytest.raises(RunError, match="holds a run of seed 5, not of seed 3") as e:
        reproduce.plan_seed(cfg, 3, d)
    assert "force=True" in str(e.value) and "move it" in str(e.value)
    assert "pass --force to retrain seed 3" in cli_message(e.value, cli.FLAGS)
    assert reproduce.plan_seed(cfg, 3, d, force=True) == "train"


def test_a_seed_dir_that_holds_no_usable_run_is_refused_clearly(tiny_run, tmp_path):
    from quadstep import config
    from quadstep.errors import RunError
    from quadstep.studies import reproduction as reproduce

    cfg = config.load(tiny_run[0] / "config.json")
    plan = lambda d, force=False: reproduce.plan_seed(cfg, 3, d, force)  # noqa: E731
    assert plan(tmp_path / "absent") == "train"
    (tmp_path / "empty").mkdir()
    assert plan(tmp_path / "empty") == "train"
    started = tmp_path / "started"  # killed between run.json and config.json
    started.mkdir()
    shutil.copy(tiny_run[0] / "run.json", started)
    (started / ".config.json.tmp-123").write_text("{")
    assert plan(started) == "train"

    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match=r"holds files but no run \(no config.json; it has notes.txt\)"):
        plan(other)
    assert plan(other, force=True) == "train"
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunError, match="exists and is not a directory"):
        plan(tmp_path / "file", force=True)

    for name, text in (("config.json", "{"), ("config.json", "[1]"), ("config.json", '{"ga": {"nope": 1}}'),
                       ("run.json", "{"), ("run.json", '{"finished": "yes"}')):  # fmt: skip
        d = _seed_dir(tiny_run, tmp_path, f"bad-{name}-{len(text)}")
        (d / name).write_text(text)
        with pytest.raises(RunError, match=f"seed 3: .*{name} is unreadable .*force=True"):
            plan(d)
        assert plan(d, force=True) == "train"
    d = _seed_dir(tiny_run, tmp_path, "no-run-json")
    (d / "run.json").unlink()
    with pytest.raises(RunError, match="holds a config.json but no run.json"):
        plan(d)


def test_every_seed_is_planned_before_any_is_trained(tiny_run, tmp_path):
    from quadstep import config
    from quadstep.errors import RunError
    from quadstep.studies import reproduction as reproduce

    cfg = config.load(tiny_run[0] / "config.json")
    _seed_dir(tiny_run, tmp_path, "seed3", seed=5)
    with pytest.raises(RunError, match="seed 5, not of seed 3"):
        reproduce.reproduce(cfg, [4, 3], tmp_path, native=False)  # seed 4 would train first
    assert not (tmp_path / "seed4").exists()
    with pytest.raises(RunError, match="seed 5, not of seed 3"):
        reproduce.reproduce(cfg, [3], tmp_path, native=False, table_only=True)


def test_a_train_made_seed_without_wall_json_is_extended_and_timed_from_run_json(tiny_run, tmp_path):
    from quadstep import config
    from quadstep.runs import judgement
    from quadstep.studies import reproduction as reproduce

    d = _seed_dir(tiny_run, tmp_path)  # made by python -m quadstep.train: no wall.json
    assert not (d / judgement.WALL).exists()
    cfg = config.load(d / "config.json")
    assert reproduce.plan_seed(config.replace(cfg, {"ga.generations": 6}), 3, d) == "extend"
    meta = json.loads((d / "run.json").read_text())
    assert meta["run_s"] > 0
    assert judgement.recorded_wall(d) == pytest.approx(meta["compile_s"] + meta["run_s"])
    (d / judgement.WALL).write_text('{"wall_s": 123.4}')
    assert judgement.recorded_wall(d) == 123.4
    (d / judgement.WALL).write_text("{")  # torn: fall back to run.json
    assert judgement.recorded_wall(d) == pytest.approx(meta["compile_s"] + meta["run_s"])
    d = _seed_dir(tiny_run, tmp_path, "never-finished", finished=False)
    meta = json.loads((d / "run.json").read_text())
    for k in ("compile_s", "run_s"):
        meta.pop(k)
    (d / "run.json").write_text(json.dumps(meta))
    assert judgement.recorded_wall(d) == 0.0


def test_a_killed_seed_is_resumed_not_retrained(tiny_run, cache_dir, tmp_path):
    """The tiny run as a kill after its last checkpoint leaves it: the reproduction finishes
    it from that checkpoint (no generation block compiled or run), to the same champion."""
    import numpy as np

    d = _seed_dir(tiny_run, tmp_path, finished=False)
    for name in ("best.npz", "summary.json"):
        (d / name).unlink()
    before = json.loads((d / "run.json").read_text())
    metrics = (d / "metrics.csv").read_text()
    p = run_cli(
        "reproduce",
        ["--seeds", "3", "--out", str(tmp_path), "--config", str(d / "config.json"), "--no-native"],
        cache_dir,
    )
    out = p.stdout + p.stderr
    assert p.returncode == 0, out
    assert "resuming it" in out and "every generation is done" in out and "compiling" not in out
    after = json.loads((d / "run.json").read_text())
    assert after["finished"] and [r["generation"] for r in after["resumes"]] == [3]
    assert (d / "metrics.csv").read_text() == metrics
    with np.load(d / "best.npz") as new, np.load(tiny_run[0] / "best.npz") as old:
        np.testing.assert_array_equal(new["genome"], old["genome"])
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert [r["seed"] for r in rows] == ["3"]
    wall = json.loads((d / "wall.json").read_text())["wall_s"]
    assert float(rows[0]["wall_s"]) == wall >= round(before["compile_s"] + before["run_s"], 1)


def _row(seed, ok, native, first, order="FR-FL-HR-HL"):
    return {
        "seed": seed, "success_mjx": ok, "success_native": native, "succeeded": None,
        "first_success_generation": first, "median_final_distance_m": 0.2, "best_fitness": 1234.5,
        "wall_s": 600.0 + seed, "climb_order": order, "paper_order_share": 0.5 if order else None,
        "front_hind_j2_ratio": 1.4 if order else None,
    }  # fmt: skip


def test_the_table_counts_successes_by_the_configured_criterion(tmp_path):
    """Rows that succeed and fail, judged by success.rate and heldout_starts from the config."""
    from quadstep import config
    from quadstep.studies import reproduction

    cfg = config.replace(config.default_config(), {"success.rate": 0.5, "success.heldout_starts": 8})
    rows = [_row(0, 0.875, 0.75, 12), _row(1, 0.5, 0.25, 40), _row(2, 0.375, 0.0, None, order="")]
    for r in rows:
        r["succeeded"] = r["success_mjx"] >= cfg.success.rate
    reproduction.write_table(rows, tmp_path, cfg)
    md = (tmp_path / "results.md").read_text()
    assert "**2 of 3 seeds succeed** (≥ 50% of 8 held-out starts" in md
    assert "| ≥ 50% |" in md and "≥ 80" not in md
    assert "median first-success generation: 26." in md and "Median wall time per seed: 601 s" in md
    lines = [ln for ln in md.splitlines() if ln.startswith("| 2 |")]
    assert len(lines) == 1 and "| no |" in lines[0] and "| – |" in lines[0]  # no order, no first success
    table = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert [r["succeeded"] for r in table] == ["True", "True", "False"]
