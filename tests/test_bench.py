"""The bench runs, prints every figure and writes them as JSON (figures are never asserted)."""

import json
import math
import os
import subprocess
import sys

import pytest

from quadstep.cli import bench  # the command line under test

TINY = ["--population", "4", "--starts", "2", "--seconds", "0.05", "--repeats", "1", "--nthread", "2"]


def _run(args, tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    return subprocess.run(
        [sys.executable, "-m", "quadstep.bench", *args],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        cwd=tmp_path,
        check=False,
    )


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_bench_prints_mjx_native_ratio_and_compile_times(tmp_path):
    """The main rows, the physics-only profile rows and one scaling row (of the main shapes, so
    its compiled code comes from the cache); the slow test below scales over populations."""
    out = tmp_path / "bench.json"
    r = _run(
        [*TINY, "--scaling-populations", "", "--scaling-seconds", "0.05", "--json", str(out)],
        tmp_path,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    for text in (
        "MJX, 2 device(s)",
        "native, 2 threads",
        "physics with the controller in its threads",
        "MJX / native throughput",
        "warm, in a fresh",
        "training (default engine: native)",
    ):
        assert text in r.stdout, r.stdout
    res = json.loads(out.read_text())
    mj, nt = res["main"][:2]
    assert (mj["engine"], nt["engine"]) == ("mjx", "native")
    assert _positive(nt["physics_s"]) and nt["host_s"] >= 0 and _positive(nt["env_steps_per_s"])
    for key in ("env_steps_per_s", "s_per_generation", "compile_s", "peak_bytes", "temp_bytes"):
        assert _positive(mj[key]), key
    assert _positive(res["mjx_over_native"]) and res["default_engine"] == "native"
    for row in (mj, nt):  # each training engine's warm start, from a fresh process
        assert _positive(row["warm_start"]["compile_s"]) and _positive(row["warm_start"]["total_s"]), row
    assert res["warm_start_s"] == nt["warm_start"]["total_s"]
    assert res["machine"]["cores"] >= 1 and res["config"]["ga"]["population"] == 4
    # the suite compiles unoptimised (conftest): the bench must say so, in its record and its first line
    assert res["machine"]["optimizations_disabled"] and "XLA optimisations OFF" in r.stdout
    profile = {row["engine"]: row for row in res["main"] if "physics only" in row["engine"]}
    assert {"mjx physics only", "native physics only"} <= profile.keys(), list(profile)
    assert all(_positive(row["env_steps_per_s"]) for row in profile.values())
    # the issue-12 headline fields: training over the open-loop ceiling, and the warm start
    assert _positive(res["train_over_open_loop"]) and _positive(res["warm_start_s"])
    assert "native open-loop ceiling" in r.stdout
    scaled = [row for row in res["scaling"] if row.get("episode_s") == 0.05]
    assert [row["engine"] for row in scaled] == ["mjx", "native"], res["scaling"]
    assert all(_positive(row["env_steps_per_s"]) for row in scaled)


@pytest.mark.slow
def test_bench_scaling_and_profile_rows(tmp_path):
    out = tmp_path / "bench.json"
    r = _run(
        [*TINY, "--scaling-populations", "4,8", "--scaling-seconds", "0.1", "--json", str(out)], tmp_path
    )
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    engines = [row["engine"] for row in res["main"]]
    assert "mjx physics only" in engines and "native physics only" in engines
    pops = [row["population"] for row in res["scaling"] if "population" in row and row["engine"] == "mjx"]
    assert pops == [4, 8]
    mem = {row["population"]: row["peak_bytes"] for row in res["scaling"] if row.get("population")}
    assert mem[8] > mem[4], "memory grows with the population"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--repeats", "0"], "--repeats=0 must be >= 1"),
        (["--scaling-populations", "64,many"], "expected comma-separated numbers"),
        (["--scaling-populations", "1"], "scaling populations must be >= 2"),
        (["--set", "world.iterations=0"], "world.iterations"),
        (["--set", "ga.popsize=3"], "Did you mean 'ga.population'"),
    ],
)
def test_bad_arguments_are_one_line_errors(args, message, capsys):
    assert bench.main(args) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
