"""`python -m quadstep.train` end to end on a tiny config."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_TRAIN

ROOT = Path(__file__).resolve().parent.parent


def train(args, cache_dir, **kw):
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir)
    env.pop("XLA_FLAGS", None)  # the CLI sets its own device count
    return subprocess.run(
        [sys.executable, "-m", "quadstep.train", *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600, **kw,
    )  # fmt: skip


# tiny_run: the session's tiny run (tests/conftest.py: TINY_TRAIN, a small video),
# trained once for every test file that reads a run directory


def test_writes_every_artifact(tiny_run):
    out, p = tiny_run
    for f in (
        "config.json",
        "run.json",
        "metrics.csv",
        "best.npz",
        "summary.json",
        "fitness.png",
        "path.png",
        "joint2.png",
    ):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert "Failed to import warp" not in p.stdout + p.stderr


def test_prints_a_line_per_block_with_speed_and_time_left(tiny_run):
    _, p = tiny_run
    lines = [line for line in p.stdout.splitlines() if line.startswith("gen ")]
    assert len(lines) == 2
    assert "steps/s" in lines[0] and "left" in lines[0] and "best" in lines[0]


def test_metrics_have_a_row_per_generation(tiny_run):
    out, _ = tiny_run
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["generation"]) for r in rows] == [0, 1, 2]
    for r in rows:
        for k in ("best", "mean", "std", "best_final_distance", "wall_s", "env_steps_per_s"):
            assert np.isfinite(float(r[k]))


def test_best_genome_loads_without_pickle_and_matches_summary(tiny_run):
    out, _ = tiny_run
    z = np.load(out / "best.npz", allow_pickle=False)
    assert z["genome"].shape == (400,)
    s = json.loads((out / "summary.json").read_text())
    assert s["heldout"]["starts"] == 4
    # best.npz's fitness is a training record of metrics.csv: the best of its generation when the
    # champion is a best-so-far record, at most that best otherwise
    rows = {int(r["generation"]): float(r["best"]) for r in csv.DictReader(open(out / "metrics.csv"))}
    gen, fit = int(z["generation"]), float(z["fitness"])
    assert fit <= rows[gen] + 1e-6
    if (
        s["champion"]["chosen_from"].startswith("best so far")
        or "the best so far at" in s["champion"]["chosen_from"]
    ):
        assert fit == pytest.approx(rows[gen], rel=1e-6)
    # re-running the champion alone from its generation's starts gives the fitness training recorded
    assert abs(s["reevaluation"]["gap"]) <= 1e-4 * abs(fit) + 1e-5


def test_config_json_is_the_resolved_config_and_reloads(tiny_run, tmp_path, cache_dir):
    out, _ = tiny_run
    d = json.loads((out / "config.json").read_text())
    assert d["ga"]["population"] == 8 and d["rollout"]["n_starts"] == 2
    from quadstep import config

    cfg = config.load(out / "config.json")
    assert cfg.rollout.episode_seconds == 1.0


def test_help_lists_the_options():
    p = subprocess.run(
        [sys.executable, "-m", "quadstep.train", "--help"], cwd=ROOT, capture_output=True, text=True
    )
    assert p.returncode == 0
    for opt in ("--population", "--generations", "--seed", "--strategy", "--out", "--set"):
        assert opt in p.stdout


@pytest.mark.parametrize(
    "args,msg",
    [
        (["--population", "0"], "ga.population"),
        (["--generations", "0"], "ga.generations"),
        (["--strategy", "elitist-ga"], "Did you mean 'elitist_ga'"),
        (["--set", "ga.populaton=8"], "Did you mean 'ga.population'"),
        (["--set", "world.step_height_ratio=0"], "step_height_ratio"),
        (["--set", "rollout.episode_seconds=-1"], "episode_seconds"),
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_written(args, msg, tmp_path, cache_dir):
    out = tmp_path / "r"
    p = train([*args, "--out", str(out)], cache_dir)
    assert p.returncode == 2, p.stderr
    assert msg in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_refuses_to_overwrite_a_run(tiny_run, cache_dir):
    out, _ = tiny_run
    before = (out / "metrics.csv").read_bytes()
    p = train([*TINY_TRAIN, "--out", str(out)], cache_dir)
    assert p.returncode == 2 and "already holds a run" in p.stderr
    assert (out / "metrics.csv").read_bytes() == before
