"""Bad input: a one-line ``error: ...`` on stderr, exit code 2, nothing written or overwritten.

Most cases call ``quadstep.train.main`` in this process (the CLI's own code path,
no jax start-up per case); two run ``python -m quadstep.train`` for real to show
the process's exit code.  Run directories for the --resume cases hold a real
checkpoint of tiny_evolver's state.
"""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

import quadstep.train as train  # the command line under test
from quadstep.core import config
from quadstep.runs import checkpoint, rundir

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "--population", "8",
    "--generations", "4",
    "--set", "ga.generations_per_call=2",
    "--set", "ga.elites=2",
    "--set", "rollout.n_starts=2",
    "--set", "rollout.episode_seconds=1.0",
    "--set", "success.heldout_starts=4",
    "--cache-dir", "",
]  # fmt: skip


def _main(args, capsys) -> tuple[int, str]:
    capsys.readouterr()
    rc = train.main([*args])
    return rc, capsys.readouterr().err


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _assert_refused(rc: int, err: str, *fragments: str):
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


# ----------------------------------------------------------------------------- config, world, strategy


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    (d / "unclosed.xml").write_text(
        '<mujoco>\n  <worldbody>\n    <body name="a">\n  </worldbody>\n</mujoco>\n'
    )
    (d / "bad_attr.xml").write_text(
        '<mujoco>\n  <worldbody>\n    <geom type="sphere" size="abc"/>\n  </worldbody>\n</mujoco>\n'
    )
    (d / "bad.json").write_text('{"ga": {"population": 8,}}')
    (d / "unknown_key.json").write_text(json.dumps({"ga": {"popsize": 8}}))
    return d


CASES = [
    # population <= 0, or one the strategy cannot use
    (["--population", "0"], ["ga.population=0 must be >= 2"]),
    (["--population", "-5"], ["ga.population=-5 must be >= 2"]),
    (["--population", "1"], ["ga.population=1 must be >= 2"]),
    (["--strategy", "open_es", "--population", "7"], ["ga.population=7", "open_es", "must be even"]),
    (["--population", "8", "--set", "ga.elites=8"], ["ga.elites=8 must be in [0, ga.population=8)"]),
    # generations, episode length <= 0
    (["--generations", "0"], ["ga.generations=0 must be >= 1"]),
    (["--generations", "-3"], ["ga.generations=-3 must be >= 1"]),
    (["--set", "rollout.episode_seconds=0"], ["rollout.episode_seconds=0.0 must be > 0"]),
    (["--set", "rollout.episode_seconds=-1"], ["rollout.episode_seconds=-1.0 must be > 0"]),
    # unknown strategy or config key: the valid ones listed, the nearest suggested
    (["--strategy", "cma-es"], ["unknown strategy 'cma-es'", "Did you mean 'cma_es'", "Valid: elitist_ga,"]),
    (["--strategy", "hill_climb"], ["unknown strategy 'hill_climb'", "Valid: elitist_ga,"]),
    (
        ["--set", "ga.populaton=8"],
        ["unknown config key 'ga.populaton'", "Did you mean 'ga.population'", "Valid keys: world.mjcf,"],
    ),
    (["--set", "gaa.population=8"], ["unknown config key 'gaa.population'", "Did you mean 'ga.population'"]),
    (["--set", "ga.population"], ["is not KEY=VALUE"]),
    (["--set", "ga.population=many"], ["ga.population='many': expected an integer"]),
    (["--config", "{files}/unknown_key.json"], ["unknown config key 'ga.popsize'", "Valid keys:"]),
    (["--config", "{files}/bad.json"], ["bad.json is not valid JSON"]),
    (["--config", "{files}/missing.json"], ["missing.json does not exist"]),
    # a step height <= 0, or one the legs cannot meet
    (["--set", "world.step_height_ratio=0"], ["world.step_height_ratio=0.0 must be > 0"]),
    (["--set", "world.step_height_ratio=-0.2"], ["world.step_height_ratio=-0.2 must be > 0"]),
    (["--set", "world.step_height_ratio=1.5"], ["world.step_height_ratio=1.5", "cannot reach its top"]),
    # an MJCF that is missing or does not parse: MuJoCo's message, with file and line
    (["--set", "world.mjcf={files}/missing.xml"], ["missing.xml does not exist"]),
    (["--set", "world.mjcf={files}/unclosed.xml"], ["unclosed.xml does not parse", "Line number=3"]),
    (["--set", "world.mjcf={files}/bad_attr.xml"], ["bad_attr.xml does not parse", "'size'", "line 3"]),
    # run options
    (["--checkpoint-every", "0"], ["--checkpoint-every 0: must be >= 1"]),
    (["--resume", "{files}/no-such-run"], ["no-such-run: no such run directory"]),
    (["--resume", "{files}"], ["it holds no run (no config.json"]),
]


@pytest.mark.parametrize("args,fragments", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(args, fragments, files, tmp_path, capsys):
    out = tmp_path / "run"
    before = _snapshot(files)
    args = [a.replace("{files}", str(files)) for a in args]
    rc, err = _main(
        [*TINY, *args, "--out", str(out)] if "--resume" not in args else [*args, "--cache-dir", ""], capsys
    )
    _assert_refused(rc, err, *fragments)
    assert not out.exists()
    assert _snapshot(files) == before


def test_the_process_exits_2_with_one_line(tmp_path, cache_dir):
    out = tmp_path / "run"
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run(
        [sys.executable, "-m", "quadstep.train", "--population", "0", "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    _assert_refused(p.returncode, p.stderr, "ga.population=0 must be >= 2")
    assert not out.exists()


# ----------------------------------------------------------------------------- run directories, checkpoints


@pytest.fixture(scope="module")
def block_state(tiny_evolver):
    """A real state after one block (2 generations) and its metrics rows."""
    ev, mx, rep = tiny_evolver
    state, m = ev.block(mx, jax.device_put(ev.init(), rep), jnp.int32(ev.cfg.ga.generations))
    m = jax.device_get(m)
    rows = [{**m.row(j), "wall_s": 0.5, "env_steps_per_s": 3200} for j in range(len(m.generation))]
    return jax.device_get(state), rows


def _make_run(d: Path, tiny_cfg, block_state, ckpt_cfg=None, versions=None) -> Path:
    """A run directory as quadstep.train leaves it after two generations (seed 0)."""
    state, rows = block_state
    d.mkdir(parents=True)
    cfg_dict = config.to_dict(tiny_cfg)
    (d / "config.json").write_text(json.dumps(cfg_dict, indent=2) + "\n")
    (d / "run.json").write_text(json.dumps({"seed": 0, "started": "2026-12-14T00:00:00+0000"}))
    rundir.write_metrics(d, rows)
    checkpoint.save(
        d, state, rows, rundir.METRIC_FIELDS, ckpt_cfg or cfg_dict, 0, versions or rundir.versions()
    )
    return d


def _damage(kind: str):
    def truncate(p: Path):
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])

    def flip(p: Path):
        data = bytearray(p.read_bytes())
        with zipfile.ZipFile(p) as z:
            info = z.getinfo("state.strategy.population.npy")
        at = info.header_offset + 30 + len(info.filename) + info.file_size // 2 + 64
        data[at] ^= 0xFF
        p.write_bytes(bytes(data))

    return {"truncated": truncate, "corrupt": flip}[kind]


@pytest.mark.parametrize("kind", ["truncated", "corrupt"])
def test_resume_refuses_a_damaged_checkpoint(kind, tmp_path, tiny_cfg, block_state, capsys):
    d = _make_run(tmp_path / "run", tiny_cfg, block_state)
    _damage(kind)(checkpoint.path_for(d, 2))
    before = _snapshot(d)
    rc, err = _main(["--resume", str(d), "--cache-dir", ""], capsys)
    _assert_refused(rc, err, "ckpt-000002.npz is corrupt or truncated", "start over with --overwrite")
    assert _snapshot(d) == before


def test_resume_refuses_a_checkpoint_of_another_config_and_shows_what_differs(
    tmp_path, tiny_cfg, block_state, capsys
):
    other = config.to_dict(config.replace(tiny_cfg, {"ga.mutation_std": 0.2, "world.timestep": 0.005}))
    d = _make_run(tmp_path / "run", tiny_cfg, block_state, ckpt_cfg=other)
    before = _snapshot(d)
    rc, err = _main(["--resume", str(d), "--cache-dir", ""], capsys)
    _assert_refused(
        rc, err, "from another config", "ga.mutation_std: 0.2 != 0.05", "world.timestep: 0.005 != 0.01"
    )
    assert _snapshot(d) == before


def test_resume_refuses_a_checkpoint_of_another_package_version(tmp_path, tiny_cfg, block_state, capsys):
    d = _make_run(
        tmp_path / "run", tiny_cfg, block_state, versions={**rundir.versions(), "quadstep": "0.0.1"}
    )
    before = _snapshot(d)
    rc, err = _main(["--resume", str(d), "--cache-dir", ""], capsys)
    now = rundir.versions()["quadstep"]
    _assert_refused(rc, err, f"other package versions: quadstep 0.0.1 (checkpoint) != {now} (now)")
    assert _snapshot(d) == before


@pytest.mark.parametrize(
    "extra,fragments",
    [
        (
            ["--set", "ga.mutation_std=0.2"],
            ["differ from the run's config.json", "ga.mutation_std: 0.05 != 0.2"],
        ),
        (["--population", "16"], ["ga.population: 8 != 16"]),
        (["--seed", "9"], ["the run has seed 0, not 9"]),
        (["--overwrite"], ["--resume and --overwrite contradict"]),
        (["--out", "elsewhere"], ["drop --out"]),
    ],
    ids=["--set", "--population", "--seed", "--overwrite", "--out"],
)
def test_resume_refuses_settings_that_differ_from_the_run(
    extra, fragments, tmp_path, tiny_cfg, block_state, capsys
):
    d = _make_run(tmp_path / "run", tiny_cfg, block_state)
    before = _snapshot(d)
    rc, err = _main(["--resume", str(d), *extra, "--cache-dir", ""], capsys)
    _assert_refused(rc, err, *fragments)
    assert _snapshot(d) == before


def test_resume_refuses_an_unreadable_run_json(tmp_path, tiny_cfg, block_state, capsys):
    d = _make_run(tmp_path / "run", tiny_cfg, block_state)
    (d / "run.json").write_text("{not json")
    before = _snapshot(d)
    rc, err = _main(["--resume", str(d), "--cache-dir", ""], capsys)
    _assert_refused(rc, err, "run.json is unreadable")
    assert _snapshot(d) == before


@pytest.mark.parametrize("holding", ["a run", "only checkpoints"])
def test_an_output_directory_holding_a_run_is_refused(holding, tmp_path, tiny_cfg, block_state, capsys):
    d = _make_run(tmp_path / "run", tiny_cfg, block_state)
    if holding == "only checkpoints":
        for f in ("config.json", "run.json", "metrics.csv"):
            (d / f).unlink()
    before = _snapshot(d)
    rc, err = _main([*TINY, "--out", str(d)], capsys)
    _assert_refused(rc, err, "already holds a run", f"--resume {d}", "--overwrite")
    assert _snapshot(d) == before


def test_an_output_path_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "run"
    f.write_text("keep me")
    rc, err = _main([*TINY, "--out", str(f)], capsys)
    _assert_refused(rc, err, "exists and is not a directory")
    assert f.read_text() == "keep me"


def test_the_process_refuses_a_truncated_checkpoint(tmp_path, cache_dir, tiny_cfg, block_state):
    d = _make_run(tmp_path / "run", tiny_cfg, block_state)
    _damage("truncated")(checkpoint.path_for(d, 2))
    before = _snapshot(d)
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir)
    env.pop("XLA_FLAGS", None)
    p = subprocess.run(
        [sys.executable, "-m", "quadstep.train", "--resume", str(d)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    _assert_refused(p.returncode, p.stderr, "corrupt or truncated")
    assert _snapshot(d) == before
