"""A careful, hostile user's probes, kept so that no change reopens one: evaluate's
arguments and a damaged run.json, huge seed ranges, a lone process whose peers never
start, genomes beyond float32, the Python API given wrong types, an upper-case genome
suffix, a second writer, and a resume that must keep what the run began without.

Each probe ends in one ``error:`` line (exit 2) or a ``QuadstepError`` that says what to do."""

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_TRAIN, run_cli
from conftest import free_port as _port
from conftest import in_process as _in_process

import quadstep as qs
from quadstep import distributed
from quadstep.cli import evaluate, sweep, train  # the command lines under test
from quadstep.runs import rundir

ROOT = Path(__file__).resolve().parent.parent


def _one_error(p: subprocess.CompletedProcess, code: int = 2) -> str:
    lines = p.stderr.strip().splitlines()
    assert p.returncode == code and len(lines) == 1 and lines[0].startswith("error: "), p.stdout + p.stderr
    return lines[0]


@pytest.fixture
def copy(tiny_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)
    return out


@pytest.mark.parametrize(
    ("seconds", "says"),
    [
        ("inf", "must be a finite number > 0"),
        ("1e12", "steps are counted in int32"),
        ("1e7", "records about"),
        ("nan", "must be a finite number > 0"),
    ],
)
def test_evaluate_refuses_an_episode_it_cannot_run(seconds, says, tiny_run, capsys):
    p = _in_process(
        evaluate.main, [str(tiny_run[0]), "--seconds", seconds, "--no-video", "--no-plots"], capsys
    )
    line = _one_error(p)
    assert f"--seconds {seconds}" in line.replace("--seconds=", "--seconds ") or "seconds" in line
    assert says in line


@pytest.mark.parametrize("seed", [1e30, 1.9, -1, "3", True, 2**32])
def test_a_run_json_whose_seed_is_no_seed_is_refused(seed, copy):
    meta = json.loads((copy / rundir.RUN).read_text())
    meta["seed"] = seed
    (copy / rundir.RUN).write_text(json.dumps(meta))
    with pytest.raises(
        qs.QuadstepError, match="is damaged: its seed .* is not an integer from 0 to 4294967295"
    ):
        qs.load(copy)


def test_a_seed_range_beyond_32_bits_or_too_long_is_refused_before_it_is_built(tmp_path, capsys):
    p = _in_process(sweep.main, ["--seeds", "0-99999999999", "--out", str(tmp_path / "s")], capsys)
    assert "a seed is an integer from 0 to 4294967295" in _one_error(p)
    p = _in_process(sweep.main, ["--seeds", "0-4000000000", "--out", str(tmp_path / "s")], capsys)
    assert "4000000001 seeds, a run each; give at most 100000" in _one_error(p)
    assert not (tmp_path / "s").exists()


def test_a_lone_process_whose_peers_never_start_stops_with_one_line(tmp_path, cache_dir):
    args = ["--num-processes", "2", "--process-id", "0", "--coordinator", f"127.0.0.1:{_port()}"]
    t0 = time.monotonic()
    p = run_cli(
        "train", [*TINY_TRAIN, *args, "--peer-timeout", "2.1", "--out", str(tmp_path / "r")], cache_dir
    )
    line = _one_error(p, distributed.PEER_LOST_EXIT)
    assert "did not all join within 10 s" in line and "--coordinator 127.0.0.1:" in line
    assert time.monotonic() - t0 < 120
    assert not (tmp_path / "r").exists()


def test_a_genome_beyond_float32_is_refused(tiny_run):
    run = qs.load(tiny_run[0])
    with pytest.raises(qs.QuadstepError, match="not finite float32 numbers"):
        run.genome_of(np.full(run.cfg.ann.n_genes, 1e300))
    with pytest.raises(qs.QuadstepError, match="give a genome file"):
        run.genome_of(5)


def test_the_api_refuses_wrong_types_with_quadstep_errors(tiny_run, tiny_cfg, tmp_path):
    run = qs.load(tiny_run[0])
    with pytest.raises(qs.QuadstepError, match="out=5: give the run directory as a path"):
        qs.train(tiny_cfg, seed=0, out=5)
    with pytest.raises(qs.QuadstepError, match="overwrite='yes': give True or False"):
        qs.train(tiny_cfg, seed=0, out=tmp_path / "x", overwrite="yes")
    with pytest.raises(qs.QuadstepError, match="give a quadstep Config"):
        qs.train({"ga": {}}, seed=0, out=tmp_path / "x")
    with pytest.raises(qs.QuadstepError, match="checkpoint_every=.3.: must be >= 1 \\(an integer\\)"):
        qs.train(tiny_cfg, seed=0, out=tmp_path / "x", checkpoint_every="3")
    with pytest.raises(qs.QuadstepError, match="start='0': give the start's index"):
        run.episode(start="0")
    with pytest.raises(qs.QuadstepError, match="starts='held-out'"):
        run.episode(starts="held-out")
    with pytest.raises(qs.QuadstepError, match="seconds='5': give the episode's length"):
        run.episode(seconds="5")
    with pytest.raises(qs.QuadstepError, match="native='yes': give True"):
        run.judge(native="yes")
    assert not (tmp_path / "x").exists()


def test_an_upper_case_genome_suffix_is_a_genome_file(copy):
    shutil.copy(copy / rundir.BEST, copy / "BEST.NPZ")
    run = qs.load(copy)
    g, _ = run.genome_of(copy / "BEST.NPZ")
    assert np.array_equal(g, run.best_genome)


def test_a_champion_of_another_network_names_the_run_not_a_genome_flag(copy, capsys):
    np.savez(copy / rundir.BEST, genome=np.zeros(7, np.float32))
    p = _in_process(evaluate.main, [str(copy), "--no-video", "--no-plots"], capsys)
    line = _one_error(p)
    assert "the run's champion" in line and "--genome" not in line


def test_a_second_writer_is_refused_before_it_compiles(copy, capsys):
    with rundir.lock(copy):  # another open file description: refused as another process would be
        p = _in_process(train.main, ["--resume", str(copy)], capsys)
    assert "another process is writing" in _one_error(p)
    assert "compiling" not in p.stdout
