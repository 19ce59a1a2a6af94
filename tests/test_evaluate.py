"""`python -m quadstep.evaluate RUN_DIR` and what notebooks use instead: qs.load(...).episode(...)."""

import json

import numpy as np
import pytest
from conftest import run_cli

import quadstep as qs
from quadstep.cli import evaluate  # the command line under test
from quadstep.model import rollout
from quadstep.runs.episode import run_episode
from quadstep.viz import video

PLOTS = ("path.png", "joint2.png", "cpg.png", "gait.png", "torso.png")


@pytest.fixture(scope="module")
def evaluated(tiny_run, cache_dir):
    """The CLI on the tiny run, MJX, with a GIF: (run_dir, out_dir, CompletedProcess)."""
    run_dir, _ = tiny_run
    p = run_cli("evaluate", [str(run_dir), "--gif"], cache_dir)
    assert p.returncode == 0, p.stdout + p.stderr
    return run_dir, run_dir / "eval-mjx-heldout0", p


def test_cli_prints_how_the_episode_went(evaluated):
    _, _, p = evaluated
    for label in ("success", "final distance", "crossed the step", "reached the goal", "fitness E"):
        assert label in p.stdout, label
    assert "Failed to import warp" not in p.stdout + p.stderr
    assert p.stderr.strip() == ""


def test_cli_writes_figures_plots_and_videos(evaluated):
    run_dir, out, p = evaluated
    fig = json.loads((out / "episode.json").read_text())
    for k in ("success", "final_distance_m", "time_to_cross_s", "time_to_goal_s", "fitness", "engine"):
        assert k in fig, k
    assert fig["engine"] == "mjx" and fig["start"] == "heldout 0"
    assert 0 < fig["final_distance_m"] < 3 and np.isfinite(fig["fitness"])
    for f in PLOTS:
        assert (out / f).stat().st_size > 5000, f
    # the run's video settings (160 x 96) at 25 fps: 1 s of 10 ms steps is 25 frames
    frames = video.read_frames(out / "episode.mp4")
    assert frames.shape == (25, 96, 160, 3)
    assert video.read_frames(out / "episode.gif").shape[1:] == (60, 100, 3)  # gif_scale 0.625
    assert str(out) in p.stdout  # the summary names where everything went


def test_cli_episode_is_the_api_episode(evaluated, tiny_mjx):
    """The command and ``Run.episode`` (as a notebook calls it) run the same episode."""
    run_dir, out, _ = evaluated
    fig = json.loads((out / "episode.json").read_text())
    run = qs.load(run_dir)
    run._engines["mjx"] = tiny_mjx  # the session's compiled rollout (the same episodes)
    ep = run_episode(run, 0)  # Run.episode
    assert ep.figures()["start"] == fig["start"] and ep.figures()["genome"] == fig["genome"]
    assert fig["final_distance_m"] == pytest.approx(float(ep.summary.final_distance), abs=1e-3)
    assert fig["fitness"] == pytest.approx(float(ep.summary.fitness), rel=1e-3)
    t = ep.trajectory
    assert t.qpos.shape == (100, 19) and t.cpg_y.shape == (100, 8, 2)
    # the video's torso is the trajectory's torso: the sensors report the state one step behind
    np.testing.assert_allclose(t.qpos[:-1, :3], t.pos[1:], atol=1e-6)


def test_training_starts_give_back_the_training_fitness(tiny_run):
    """The champion's training fitness is its starts' aggregate (the worst, by default), re-run
    alone by the engine that trained it: exactly (a native episode does not depend on its batch)."""
    from quadstep import engines

    run = qs.load(tiny_run[0])
    assert run.meta["engine"] == "native"  # rollout.engine="auto" on a CPU
    k = run.cfg.rollout.n_starts
    starts = rollout.run_starts(run.world, run.cfg, run.seed, "training", run.best.generation)
    per_start = (
        engines.make(run.world, run.cfg, 1, k, name="native")
        .run(run.best_genome[None], starts)
        .summary.fitness
    )
    assert float(rollout.aggregate(run.cfg, per_start)[0]) == run.best.fitness
    assert run.summary["reevaluation"] == {**run.summary["reevaluation"], "gap": 0.0, "engine": "native"}


def test_native_engine_runs_the_same_gait(evaluated, cache_dir):
    run_dir, out, _ = evaluated
    p = run_cli("evaluate", [str(run_dir), "--engine", "native", "--no-video", "--no-plots"], cache_dir)
    assert p.returncode == 0, p.stdout + p.stderr
    native = json.loads((run_dir / "eval-native-heldout0" / "episode.json").read_text())
    mjx = json.loads((out / "episode.json").read_text())
    assert native["engine"] == "native"
    # 1 s of the same controller on another simulator: the torso ends within a few cm
    assert native["final_distance_m"] == pytest.approx(mjx["final_distance_m"], abs=0.05)


def test_a_genome_file_replaces_the_best(tiny_run, tmp_path):
    from quadstep import config
    from quadstep.model import ann

    n = config.default_config().ann.n_genes
    g = np.asarray(ann.prior_mean(config.default_config().ann), np.float32)
    np.save(tmp_path / "g.npy", g)
    np.savez(tmp_path / "g.npz", genome=g)
    run = qs.load(tiny_run[0])
    for f in ("g.npy", "g.npz"):
        genome, source = run.genome_of(tmp_path / f)
        assert genome.shape == (n,) and np.array_equal(genome, g)
        assert source.endswith(f)
    champion, source = run.genome_of()
    assert np.array_equal(champion, run.best_genome) and source.endswith("best.npz")


def _bad(tmp_path, tiny_run):
    run_dir = str(tiny_run[0])
    (tmp_path / "empty").mkdir()
    np.save(tmp_path / "short.npy", np.zeros(10, np.float32))
    np.savez(tmp_path / "other.npz", weights=np.zeros(400, np.float32))
    return {
        "no dir": ([str(tmp_path / "nope")], "no such run directory"),
        "no run": ([str(tmp_path / "empty")], "it holds no run (no config.json"),
        "short genome": ([run_dir, "--genome", str(tmp_path / "short.npy")], "needs 400 floats"),
        "npz without genome": ([run_dir, "--genome", str(tmp_path / "other.npz")], "no array named 'genome'"),
        "start": ([run_dir, "--start", "9"], "choose 0..3"),
        "video size": ([run_dir, "--set", "video.width=161"], "even"),
        "key": ([run_dir, "--set", "video.widht=160"], "Did you mean 'video.width'"),
        "seconds": ([run_dir, "--seconds", "0"], "--seconds 0"),
    }


@pytest.mark.parametrize(
    "case",
    ["no dir", "no run", "short genome", "npz without genome", "start", "video size", "key", "seconds"],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, tmp_path, tiny_run, capsys):
    args, msg = _bad(tmp_path, tiny_run)[case]
    before = sorted(p.name for p in tiny_run[0].iterdir())
    rc = evaluate.main([*args, "--cache-dir", ""])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err, err
    assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tiny_run[0].iterdir()) == before


def test_help_names_every_option_with_its_default():
    text = evaluate.build_parser().format_help()
    for opt in (
        "--genome",
        "--start",
        "--starts",
        "--engine",
        "--seconds",
        "--out",
        "--no-video",
        "--gif",
        "--set",
    ):
        assert opt in text, opt
    assert "(default: heldout)" in text and "(default: mjx)" in text and "(default: 0)" in text
