"""experiments/reproduce_paper.py tabulates finished runs: the table, the figures, the columns."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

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
    from quadstep.core import config
    from quadstep.studies import reproduction as reproduce

    run_dir = tiny_run[0]
    cfg = config.load(run_dir / "config.json")
    assert reproduce.plan_seed(cfg, run_dir, force=False) == "keep"
    assert reproduce.plan_seed(cfg, run_dir, force=True) == "train"
    longer = config.replace(cfg, {"ga.generations": cfg.ga.generations + 5})
    assert reproduce.plan_seed(longer, run_dir, force=False) == "extend"
    shorter = config.replace(cfg, {"ga.generations": 1})
    with pytest.raises(ValueError, match="more than the 1 asked"):
        reproduce.plan_seed(shorter, run_dir, force=False)
    with pytest.raises(ValueError, match="another config .*ga.population"):
        reproduce.plan_seed(config.default_config(), run_dir, force=False)
