"""Bad input: a one-line ``error: ...`` on stderr, exit code 2, nothing written or overwritten.

Most cases call ``quadstep.train.main`` in this process (the CLI's own code path,
no jax start-up per case); two run ``python -m quadstep.train`` for real to show
the process's exit code.  Run directories for the --resume cases hold a real
checkpoint of tiny_evolver's state.  ``NEW_CASES`` (issue 11 items 4-5): values that
are not numbers, percentiles outside 0..100, integers beyond int32 and seeds beyond
32 bits, files that are no config, geometry MuJoCo cannot build; and two things that
must not stop a run: a MUJOCO_GL that MuJoCo refuses, a stdout closed early.
"""

import ctypes.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest
from conftest import TINY_SETS, TINY_TRAIN, in_process
from conftest import assert_one_error_line as _assert_refused
from conftest import snapshot as _snapshot

from quadstep import config
from quadstep.cli import train  # the command line under test
from quadstep.model import world
from quadstep.runs import checkpoint, rundir

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "--population", "8",
    "--generations", "4",
    *TINY_SETS,
    "--cache-dir", "",
]  # fmt: skip


def _main(args, capsys) -> tuple[int, str]:
    p = in_process(train.main, args, capsys)
    return p.returncode, p.stderr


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
    # config files that are no config (issue 11 item 4) or hold values that are not numbers
    (d / "list.json").write_text("[1, 2]")
    (d / "null.json").write_text("null")
    (d / "string.json").write_text('"ga.population=8"')
    (d / "latin1.json").write_bytes(b'{"world": {"mjcf": "sc\xe8ne.xml"}}')
    (d / "empty.json").write_text("")
    (d / "a_directory.json").mkdir()
    (d / "section.json").write_text('{"ga": 8}')
    (d / "nested.json").write_text('{"ga": {"population": [1]}}')
    (d / "bool.json").write_text('{"ga": {"population": true}}')
    (d / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (d / "long_int.json").write_text('{"ga": {"population": ' + "9" * 5000 + "}}")
    (d / "nan.json").write_text('{"world": {"goal_y": NaN}}')
    (d / "inf.json").write_text('{"ga": {"mutation_std": Infinity}}')
    (d / "minus_inf.json").write_text('{"world": {"goal_x": -Infinity}}')
    (d / "1e400.json").write_text('{"rollout": {"episode_seconds": 1e400}}')
    # a scene whose goal site (and its sensor) is missing: load used to die in AttributeError
    nogoal = d / "nogoal"
    nogoal.mkdir()
    for f in Path(world.mjcf_path(world.WorldConfig())).parent.glob("*.xml"):
        keep = [ln for ln in f.read_text().splitlines() if 'name="goal"' not in ln]
        (nogoal / f.name).write_text("\n".join(keep))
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
    # a step height <= 0 (one the legs cannot reach is built, with a warning: test_terrain)
    (["--set", "world.step_height_ratio=0"], ["world.step_height_ratio=0.0 must be > 0"]),
    (["--set", "world.step_height_ratio=-0.2"], ["world.step_height_ratio=-0.2 must be > 0"]),
    # an MJCF that is missing or does not parse: MuJoCo's message, with file and line
    (["--set", "world.mjcf={files}/missing.xml"], ["missing.xml does not exist"]),
    (["--set", "world.mjcf={files}/unclosed.xml"], ["unclosed.xml does not parse", "Line number=3"]),
    (["--set", "world.mjcf={files}/bad_attr.xml"], ["bad_attr.xml does not parse", "'size'", "line 3"]),
    # run options
    (["--checkpoint-every", "0"], ["--checkpoint-every 0: must be >= 1"]),
    (["--resume", "{files}/no-such-run"], ["no-such-run: no such run directory"]),
    (["--resume", "{files}"], ["it holds no run (no config.json"]),
]

INF = "must be a finite number (not NaN or infinity)"
INT32 = "out of range; an integer field must be within +-2147483647"
AGGREGATE = "choose 'mean', 'min' or 'qNN', the NN-th percentile, NN an integer from 0 to 100"
SEED = "a seed is an integer from 0 to 4294967295"
NEW_CASES = [
    # 1. values that are not numbers: NaN, infinity (--set and JSON files alike)
    (["--set", "world.goal_y=NaN"], [f"world.goal_y=nan: {INF}"]),
    (["--set", "ga.mutation_std=inf"], [f"ga.mutation_std=inf: {INF}"]),
    (["--set", "ga.mutation_std=Infinity"], [f"ga.mutation_std=inf: {INF}"]),
    (["--set", "world.goal_x=-Infinity"], [f"world.goal_x=-inf: {INF}"]),
    (["--set", "world.goal_y=1e400"], [f"world.goal_y=inf: {INF}"]),
    (["--set", "rollout.episode_seconds=nan"], [f"rollout.episode_seconds=nan: {INF}"]),
    (["--set", "cpg.tau_prime=inf"], [f"cpg.tau_prime=inf: {INF}"]),
    (["--set", "success.rate=NaN"], [f"success.rate=nan: {INF}"]),
    (["--set", "video.lead=-inf"], [f"video.lead=-inf: {INF}"]),
    (["--config", "{files}/nan.json"], [f"world.goal_y=nan: {INF}"]),
    (["--config", "{files}/inf.json"], [f"ga.mutation_std=inf: {INF}"]),
    (["--config", "{files}/minus_inf.json"], [f"world.goal_x=-inf: {INF}"]),
    (["--config", "{files}/1e400.json"], [f"rollout.episode_seconds=inf: {INF}"]),
    # 2. a percentile outside 0..100
    (["--set", "rollout.aggregate=q999"], ["rollout.aggregate='q999'", AGGREGATE]),
    (["--set", "rollout.aggregate=q-1"], ["rollout.aggregate='q-1'", AGGREGATE]),
    (["--set", "rollout.aggregate=q101"], ["rollout.aggregate='q101'", AGGREGATE]),
    (["--set", "rollout.aggregate=q"], ["rollout.aggregate='q'", AGGREGATE]),
    (["--set", "rollout.aggregate=qq"], ["rollout.aggregate='qq'", AGGREGATE]),
    (["--set", "rollout.aggregate=q²"], ["rollout.aggregate='q²'", AGGREGATE]),
    # 3. integers beyond what the code counts in (int32), bools for ints, seeds jax would alias
    (["--generations", "3000000000"], [f"ga.generations=3000000000: {INT32}"]),
    (["--population", "3000000000"], [f"ga.population=3000000000: {INT32}"]),
    (["--population", "1e20"], ["argument --population: invalid int value: '1e20'"]),
    (["--set", "ga.population=1e20"], [f"ga.population=100000000000000000000: {INT32}"]),
    (["--set", "ga.population=" + "9" * 5000], ["ga.population='999", "...: expected an integer"]),
    (["--set", "ga.population=true"], ["ga.population=True: expected an integer"]),
    (["--set", "ga.generations_per_call=3000000000"], [f"ga.generations_per_call=3000000000: {INT32}"]),
    (["--set", "ga.elites=3000000000"], [f"ga.elites=3000000000: {INT32}"]),
    (["--set", "rollout.n_starts=3000000000"], [f"rollout.n_starts=3000000000: {INT32}"]),
    (
        ["--set", "rollout.n_starts=1073741824"],
        ["ga.population=8 x rollout.n_starts=1073741824 episodes a generation: must be <= 2147483647"],
    ),
    (["--set", "success.heldout_starts=3000000000"], [f"success.heldout_starts=3000000000: {INT32}"]),
    (["--set", "ga.champion_starts=3000000000"], [f"ga.champion_starts=3000000000: {INT32}"]),
    (["--set", "ga.champion_candidates=-3000000000"], [f"ga.champion_candidates=-3000000000: {INT32}"]),
    (["--set", "world.iterations=2147483648"], [f"world.iterations=2147483648: {INT32}"]),
    (
        ["--set", "world.timestep=1e-12"],
        ["world.timestep=1e-12 is 1e+12 steps an episode: must be <= 2147483647"],
    ),
    (["--seed", str(2**64)], ["argument --seed: 18446744073709551616 is out of range", SEED]),
    (["--seed", str(2**32)], ["argument --seed: 4294967296 is out of range", SEED]),
    (["--seed", "-1"], ["argument --seed: -1 is out of range", SEED]),
    (["--seed", "1.5"], ["argument --seed: '1.5' is not an integer"]),
    (["--devices", "-1"], ["argument --devices: -1 must be >= 0"]),
    # 4. config files that are no config
    (["--config", "{files}/list.json"], ["must be a mapping of sections", "not a list ([1, 2])"]),
    (["--config", "{files}/null.json"], ["must be a mapping of sections", "not null"]),
    (["--config", "{files}/string.json"], ["must be a mapping of sections", "not a string"]),
    (["--config", "{files}/latin1.json"], ["latin1.json is not UTF-8 text (byte 22)"]),
    (["--config", "{files}/empty.json"], ["empty.json is empty"]),
    (["--config", "{files}/a_directory.json"], ["a_directory.json is a directory"]),
    (
        ["--config", "{files}/section.json"],
        ["config section 'ga' must be a mapping of fields", "not a number (8)"],
    ),
    (["--config", "{files}/nested.json"], ["ga.population=[1]: expected an integer"]),
    (["--config", "{files}/bool.json"], ["ga.population=True: expected an integer"]),
    (["--config", "{files}/deep.json"], ["deep.json is JSON nested too deeply to read"]),
    (["--config", "{files}/long_int.json"], ["long_int.json holds a number too long to read"]),
    # 5. geometry MuJoCo cannot build (it raised ValueError, TypeError or AttributeError)
    (["--set", "world.step_width=0"], ["world.step_width=0.0 must be >= 0.001 m"]),
    (["--set", "world.step_width=-1"], ["world.step_width=-1.0 must be >= 0.001 m"]),
    (["--set", "world.step_height_ratio=5e-324"], ["world.step_height_ratio=5e-324 makes a step 0 m high"]),
    (["--set", "world.step_height_ratio=1e-6"], ["world.step_height_ratio=1e-06 makes a step 2e-07 m high"]),
    (["--set", "world.goal_y=2"], ["world.goal_y=2.0 must lie on the step: |goal_y| < step_width / 2 = 1.5"]),
    (["--set", "world.step_depth=1e30"], ["world.step_depth=1e+30 is too far", "within 1000 m"]),
    # 6. finite numbers that overflow the engines' float32
    (["--set", "rollout.yaw_noise_deg=1e308"], ["rollout.yaw_noise_deg=1e+308: beyond float32's range"]),
    (["--set", "world.step_depth=-1e300"], ["world.step_depth=-1e+300: beyond float32's range"]),
    (["--set", "ga.mutation_std=3.5e38"], ["ga.mutation_std=3.5e+38: beyond float32's range"]),
    # 7. a block longer than memory holds, start sets too large for it
    (["--set", "ga.champion_starts=100000000"], ["needs about", "ga.champion_starts"]),
    (["--set", "success.heldout_starts=100000000"], ["needs about", "success.heldout_starts"]),
    (["--set", "world.mjcf={files}/nogoal/scene.xml"], ["the MJCF has no site named 'goal'"]),
]
CASES += NEW_CASES


@pytest.mark.parametrize("args,fragments", CASES, ids=[" ".join(a)[:70] for a, _ in CASES])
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


def test_an_unreadable_config_file_is_refused(tmp_path, capsys):
    f = tmp_path / "secret.json"
    f.write_text(json.dumps({"ga": {"population": 8}}))
    f.chmod(0)
    try:
        if os.access(f, os.R_OK):  # root reads it anyway (test_config_values fakes the error)
            pytest.skip("running as root: chmod 000 does not stop reads")
        rc, err = _main([*TINY, "--config", str(f), "--out", str(tmp_path / "run")], capsys)
    finally:
        f.chmod(0o644)
    _assert_refused(rc, err, "secret.json cannot be read: Permission denied")
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- the environment, stdout

_RENDER = """
import os, quadstep, mujoco
from quadstep.model import world
from quadstep.viz import video
w = world.load()
print("MUJOCO_GL left:", os.environ.get("MUJOCO_GL"))
try:
    next(video.render(w, w.model.qpos0[None]))
except video.VideoError as e:
    print("VideoError:", e)
"""


@pytest.mark.parametrize("value", ["nosuch", "osmesa"])
def test_a_mujoco_gl_that_mujoco_refuses_stops_only_videos(value):
    """MUJOCO_GL=nosuch made ``import mujoco`` raise (osmesa without libOSMesa too): now
    quadstep takes it out of the environment, mujoco imports, and a video says what to set."""
    if value == "osmesa" and ctypes.util.find_library("OSMesa"):
        pytest.skip("OSMesa is installed here: MUJOCO_GL=osmesa works")
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = value
    p = subprocess.run(
        [sys.executable, "-c", _RENDER], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stderr
    assert "MUJOCO_GL left: None" in p.stdout, p.stdout
    assert f"VideoError: MUJOCO_GL={value!r}" in p.stdout and "MUJOCO_GL=egl" in p.stdout, p.stdout


def test_training_goes_on_when_stdout_is_closed_and_mujoco_gl_is_bad(tmp_path, cache_dir):
    """``python -m quadstep.train ... | head -1`` with MUJOCO_GL=nosuch: the run completes
    (exit 0), printing nothing more after the reader has gone, and its video is the only
    thing it goes without."""
    out = tmp_path / "run"
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir, MUJOCO_GL="nosuch")
    env.pop("XLA_FLAGS", None)
    env.pop("DISPLAY", None)
    p = subprocess.Popen(
        [sys.executable, "-m", "quadstep.train", *TINY_TRAIN, "--no-plots", "--out", str(out)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = p.stdout.readline()
    p.stdout.close()  # as head -1 does
    _, err = p.communicate(timeout=600)
    assert first.startswith("config"), first
    assert p.returncode == 0, err
    assert "BrokenPipeError" not in err and "Exception ignored" not in err, err
    assert rundir.is_finished(out)
    summary = json.loads((out / rundir.SUMMARY).read_text())
    assert "MUJOCO_GL='nosuch'" in summary["video"]["error"], summary["video"]
    assert not (out / rundir.VIDEO).exists()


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
    meta = {
        "seed": 0,
        "engine": "native",
        "started": "2026-12-14T00:00:00+0000",
    }  # rollout.engine="auto" on CPU
    (d / "run.json").write_text(json.dumps(meta))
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
