"""Stopping at success (ga.until_success): the run stops once a candidate succeeds from the
validation starts, records when, resumes as finished, and evolves exactly as a full run.

The runs are real (native training, MJX final judgement) in an easy world where a few
random genomes already reach the goal: a step of 0.05 x leg B at 0.31 m, the goal at 0.9 m,
6 s episodes, success.rate and ga.stop_rate 0.25 of 4 validation and 4 confirmation starts (as
many as the held-out judgement's: one compiled MJX judgement serves all three).
"""

import json
import math
import shutil

import numpy as np
import pytest
from conftest import run_cli

from quadstep import config
from quadstep.errors import ConfigError
from quadstep.model import rollout
from quadstep.runs import rundir, until_success

EASY = [
    "--population", "16",
    "--set", "ga.generations_per_call=2",
    "--set", "ga.elites=2",
    "--set", "rollout.n_starts=2",
    "--set", "rollout.episode_seconds=6.0",
    "--set", "success.heldout_starts=4",
    "--set", "ga.champion_starts=4",
    "--set", "success.rate=0.25",
    "--set", "ga.stop_rate=0.25",
    "--set", "ga.confirm_starts=4",
    "--set", "success.robust_starts=0",
    "--set", "world.step_x=0.31",
    "--set", "world.goal_x=0.9",
    "--set", "world.step_height_ratio=0.05",
    "--seed", "3",
    "--no-video",
    "--no-plots",
]  # fmt: skip


@pytest.fixture(scope="module")
def stopped(tmp_path_factory, cache_dir):
    """A run of at most 8 generations that stops at success: (run_dir, CompletedProcess)."""
    out = tmp_path_factory.mktemp("until") / "run"
    p = run_cli("train", [*EASY, "--generations", "8", "--out", str(out)], cache_dir)
    assert p.returncode == 0, p.stdout + p.stderr
    return out, p


def test_the_run_stops_at_success_and_records_when(stopped):
    out, p = stopped
    rows = rundir.read_metrics(out)
    assert "stopping at success" in p.stdout + p.stderr
    assert len(rows) == 2  # the first block succeeds; 8 generations were allowed
    assert math.isnan(rows[0]["validation_success"])  # checked at a block's end only
    assert rows[1]["validation_success"] >= 0.25
    assert 0 < rows[0]["elapsed_s"] <= rows[1]["elapsed_s"]
    s = json.loads((out / rundir.SUMMARY).read_text())["until_success"]
    assert s["stopped"] and s["enabled"]
    assert s["success_generation"] == 1
    assert s["time_to_success_s"] == rows[1]["elapsed_s"]
    assert s["validation_success"] == rows[1]["validation_success"]
    champion = json.loads((out / rundir.SUMMARY).read_text())["champion"]
    assert champion["confirmation_success"] >= 0.25  # judged with a genome that passed both sets
    meta = rundir.read_meta(out)
    assert meta["generations_run"] == 2 and meta["generations"] == 8
    assert (out / "checkpoints" / "ckpt-000002.npz").is_file()


@pytest.fixture(scope="module")
def unstopped_rows():
    """The stopped run's first 4 generations run without the check (the compiled block
    alone, in this process): metrics rows, wall-clock columns aside."""
    import importlib

    import jax

    from quadstep.evolve import generation as evolve
    from quadstep.model import world as world_mod

    train = importlib.import_module("quadstep.cli.train")
    cfg = train.resolve_config(train.build_parser().parse_args([*EASY, "--generations", "8"]))
    ev = evolve.Evolver(world_mod.load(cfg.world), cfg, seed=3, engine="native")
    state, rows = ev.init(), []
    for _ in range(2):
        state, m = ev.block(None, state, np.int32(8))
        m = jax.device_get(m)
        rows += [{**m.row(j), "stage": 0} for j in range(len(m.generation))]  # no curriculum: stage 0
    return rows


def _evolved(rows):
    skip = (*rundir.WALL_FIELDS, "validation_success")
    return [{k: v for k, v in r.items() if k not in skip} for r in rows]


def test_the_check_changes_no_generation(stopped, unstopped_rows):
    """The check only reads the state: the same generations run without it give the stopped
    run's rows, bit for bit."""
    assert _evolved(rundir.read_metrics(stopped[0])) == unstopped_rows[:2]
    assert len(unstopped_rows) == 4  # and it would have gone on


def test_a_stopped_run_continues_past_its_stop(stopped, unstopped_rows, tmp_path, cache_dir):
    """--resume with --no-until-success continues a run that stopped at success (a false
    stop, say) to ga.generations, bit for bit as the run would have gone on without the
    stop; config.json and run.json record the change."""
    out = tmp_path / "run"
    shutil.copytree(stopped[0], out)
    p = run_cli("train", ["--resume", str(out), "--no-until-success", "--no-video", "--no-plots"], cache_dir)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "past its stop at success (generation 2)" in p.stdout + p.stderr
    rows = rundir.read_metrics(out)
    assert len(rows) == 8 and _evolved(rows)[:4] == unstopped_rows
    assert not config.load(out / "config.json").ga.until_success
    (resumed,) = rundir.read_meta(out)["resumes"]
    assert resumed["changed"] == ["ga.until_success: true != false"]
    assert not json.loads((out / rundir.SUMMARY).read_text())["until_success"]["stopped"]


def test_a_run_stopped_at_success_resumes_as_finished(stopped, tmp_path, cache_dir):
    """Killed after the success checkpoint, before its summary: --resume judges it and
    evolves no further; resumed again, it says there is nothing to do."""
    out = tmp_path / "run"
    shutil.copytree(stopped[0], out)
    (out / rundir.SUMMARY).unlink()
    meta = rundir.read_meta(out)
    meta.pop("finished")
    rundir.write_meta(out, meta)
    p = run_cli("train", ["--resume", str(out), "--no-video", "--no-plots"], cache_dir)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "stopped at success" in p.stdout + p.stderr
    assert len(rundir.read_metrics(out)) == 2
    assert json.loads((out / rundir.SUMMARY).read_text())["until_success"]["stopped"]
    p = run_cli("train", ["--resume", str(out), "--generations", "20"], cache_dir)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "nothing to resume" in p.stdout + p.stderr
    assert len(rundir.read_metrics(out)) == 2


def test_the_check_runs_each_genome_once(tiny_world, tiny_cfg, tiny_evolver):
    ev, _, _ = tiny_evolver
    cfg = tiny_cfg.replace(**{"ga.champion_starts": 4, "ga.confirm_starts": 4})
    check = until_success.SuccessCheck(tiny_world, cfg, seed=0)
    state = ev.init()
    rate = check(state)
    seen = dict(check.seen)
    assert 0.0 <= rate <= 1.0 and len(seen) >= 1
    assert check(state) == rate and check.seen == seen  # nothing new: nothing run
    assert not until_success.reached(cfg, rate) or rate >= cfg.success.rate


def test_the_first_starts_leave_out_only_candidates_that_cannot_pass():
    """ga.check_first_starts: every candidate runs from the first starts, and from the rest
    only those that can still reach ga.stop_rate; a candidate's rate depends on its genome
    only, not on the candidates checked with it (a resumed run checks what it did)."""
    from quadstep import engines
    from quadstep.model import ann
    from quadstep.model import world as world_mod

    easy = {"world.step_x": 0.31, "world.goal_x": 0.9, "world.step_height_ratio": 0.05}
    cfg = config.default_config().replace(
        {**easy, "rollout.episode_seconds": 6.0, "ga.champion_starts": 8, "ga.champion_candidates": 8,
         "success.rate": 0.25, "ga.stop_rate": 0.625, "ga.check_first_starts": 4}
    )  # fmt: skip
    w = world_mod.load(cfg.world)
    rng = np.random.default_rng(0)
    mean = np.asarray(ann.prior_mean(cfg.ann), np.float32)
    genomes = np.stack(
        [mean + s * rng.standard_normal(mean.shape).astype(np.float32) for s in [0] + [0.3] * 8]
    )
    check = until_success.SuccessCheck(w, cfg, seed=1)
    assert (check.first, check.need) == (4, 5)  # 5 of 8 reach 0.625: 1 of the first 4 at least
    got = check._validation(list(genomes))
    first = (
        engines.make(w, cfg, 9, 4, name="native")
        .run(genomes, until_success._take(check.starts, slice(0, 4)))
        .success
    )  # (9, 4), as the check's first stage runs them
    alive = first.sum(axis=1) >= 1
    assert 0 < alive.sum() < 9, f"{alive.sum()} of 9 candidates can pass: the test needs some of each"
    assert list(check.rest_engines) == [int(alive.sum())]
    np.testing.assert_array_equal(got[~alive], 0.0)
    assert not until_success.reached(cfg, got[~alive]).any()
    # the same genomes checked with others, or alone: the same rates
    alone = until_success.SuccessCheck(w, cfg, seed=1)
    for i in np.flatnonzero(alive)[:2]:
        assert alone._validation([genomes[i]])[0] == got[i]
    np.testing.assert_array_equal(alone._validation(list(genomes[::-1]))[::-1], got)
    # no staging: one batch of every start, the rate of all of them
    whole = until_success.SuccessCheck(w, cfg.replace(**{"ga.check_first_starts": 0}), seed=1)
    assert whole.first == 8 and whole.rest_engines == {}
    ok = engines.make(w, cfg, 9, 8, name="native").run(genomes, check.starts).success
    np.testing.assert_array_equal(whole._validation(list(genomes)), ok.mean(axis=1))


def test_stopped_reads_the_last_row():
    cfg = config.default_config()
    assert until_success.stopped(cfg, [{"validation_success": float("nan")}, {"validation_success": 0.9}])
    assert not until_success.stopped(cfg, [{"validation_success": 0.5}])
    assert not until_success.stopped(cfg, [{"validation_success": ""}])
    assert not until_success.stopped(cfg, [])
    off = cfg.replace(**{"ga.until_success": False})
    assert not until_success.stopped(off, [{"validation_success": 0.9}])


def test_the_stop_rate_is_at_least_the_judgements():
    cfg = config.default_config()
    assert cfg.ga.stop_rate >= cfg.success.rate
    with pytest.raises(ConfigError, match=r"ga.stop_rate=0.5 must be in \[success.rate=0.8, 1\]"):
        config.validate(cfg.replace(**{"ga.stop_rate": 0.5}))


def test_until_success_needs_validation_starts():
    cfg = config.default_config().replace(**{"ga.champion_starts": 0})
    with pytest.raises(ConfigError, match="ga.champion_starts >= 1, or ga.until_success=false"):
        config.validate(cfg)
    config.validate(cfg.replace(**{"ga.until_success": False}))


def test_a_saved_config_without_the_field_ran_every_generation(tmp_path):
    """A run's config.json from before until_success existed ran every generation; a
    --config file without it takes today's default."""
    d = config.to_dict(config.default_config())
    del d["ga"]["until_success"], d["ga"]["confirm_starts"]
    path = tmp_path / "config.json"
    path.write_text(json.dumps(d))
    old = config.load_saved(path)
    assert old.ga.until_success is False and old.ga.confirm_starts == 0
    assert config.load(path).ga.until_success is True and config.load(path).ga.confirm_starts == 32


def test_the_confirmation_starts_are_their_own(tiny_world, tiny_cfg):
    """The confirmation starts are drawn from their own key: not the validation starts, not
    the held-out ones, and the same for the same seed (a resumed run checks what it did)."""

    cfg = tiny_cfg.replace(**{"ga.champion_starts": 4, "ga.confirm_starts": 4, "success.heldout_starts": 4})
    sets = {w: np.asarray(rollout.run_starts(tiny_world, cfg, 5, w).qpos) for w in ("validation", "heldout")}
    conf = np.asarray(rollout.run_starts(tiny_world, cfg, 5, "confirmation").qpos)
    assert conf.shape == sets["validation"].shape
    assert all(not np.allclose(conf, q) for q in sets.values())
    np.testing.assert_array_equal(
        conf, np.asarray(rollout.run_starts(tiny_world, cfg, 5, "confirmation").qpos)
    )


def test_the_flag_sets_the_field():
    import importlib

    train = importlib.import_module("quadstep.cli.train")
    p = train.build_parser()
    assert train.resolve_config(p.parse_args(["--no-until-success"])).ga.until_success is False
    assert train.resolve_config(p.parse_args(["--until-success"])).ga.until_success is True
    assert train.resolve_config(p.parse_args([])).ga.until_success is True


def test_paper_plain_runs_every_generation():
    from pathlib import Path

    cfg = config.load(Path(__file__).resolve().parent.parent / "experiments" / "paper_plain.json")
    assert cfg.ga.until_success is False and cfg.ga.champion_starts == 0
    assert np.isfinite(cfg.ga.mutation_std)
