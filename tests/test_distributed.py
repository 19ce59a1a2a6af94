"""Runs over several processes (``quadstep.distributed``): real ``python -m quadstep.train``
processes on this machine, one CPU device each, joined by ``jax.distributed`` (gloo)."""

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_SETS, TINY_TRAIN, run_cli
from conftest import free_port as _port

from quadstep import distributed

ROOT = Path(__file__).resolve().parent.parent
WALL = ("wall_s", "env_steps_per_s", "elapsed_s")
FITNESS_COLUMNS = ("best", "mean", "std", "worst", "q25", "median", "q75", "best_ever", "best_final_distance")


def _launch(args: list[list[str]], cache_dir: str) -> list[subprocess.Popen]:
    """One train process per argument list, joined into one run (process i gets args[i])."""
    port = _port()
    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    n = len(args)
    return [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "quadstep.train",
                *a,
                "--num-processes",
                str(n),
                "--process-id",
                str(i),
                "--coordinator",
                f"127.0.0.1:{port}",
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        for i, a in enumerate(args)
    ]


def _wait(procs, timeout: float = 300) -> list[tuple[int, str, str]]:
    out = []
    for p in procs:
        o, e = p.communicate(timeout=timeout)
        out.append((p.returncode, o, e))
    return out


def _metrics(run: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(open(run / "metrics.csv"))]


def _same_run(a: Path, b: Path, rounding: bool = False) -> None:
    """best.npz and metrics.csv (wall-clock columns aside) equal bit for bit; rounding: the
    fitness figures may differ in float32's last bits (each process runs half the
    population: XLA sums a 2-device program's fitness in another order, and on some CPUs the
    controller's matrix products round a batch of other rows otherwise: measured on an AVX2
    AMD EPYC, 17 Dec 2026; on the Intel Xeon before only the mean differed); best.npz, the
    genomes chosen, still bit for bit."""
    x, y = np.load(a / "best.npz"), np.load(b / "best.npz")
    assert x.files == y.files
    for k in x.files:
        np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    ma, mb = _metrics(a), _metrics(b)
    assert len(ma) == len(mb)
    for ra, rb in zip(ma, mb, strict=True):
        if rounding:
            fa, fb = ({k: float(r.pop(k)) for k in FITNESS_COLUMNS} for r in (ra, rb))
            for k in FITNESS_COLUMNS:
                np.testing.assert_allclose(fa[k], fb[k], rtol=1e-5, atol=1e-5, err_msg=k)
        assert ra == rb


def test_a_killed_process_stops_the_other_and_the_run_resumes_as_one_process_makes_it(
    tiny_run, cache_dir, tmp_path
):
    """Two processes (native engine) run tiny_run's run. Process 1 is killed after the first
    checkpoint: process 0 stops within its heartbeat timeout, with one error line and exit
    code PEER_LOST_EXIT, and writes nothing half. Resumed by two processes, the run is the one
    process's run (tiny_run): its genomes to the last bit, its fitness figures to float32
    rounding (``_same_run``)."""
    out = tmp_path / "run"
    args = [*TINY_TRAIN, "--out", str(out), "--no-video", "--no-plots", "-q", "--peer-timeout", "4"]
    procs = _launch([args, args], cache_dir)
    ckpts = out / "checkpoints"
    deadline = time.monotonic() + 240
    while not (ckpts.is_dir() and any(ckpts.glob("*.npz"))) and time.monotonic() < deadline:
        assert procs[0].poll() is None, procs[0].communicate()
        time.sleep(0.02)
    procs[1].send_signal(signal.SIGKILL)
    killed = time.monotonic()
    (rc, _, err), (rc1, _, _) = _wait(procs, timeout=120)
    assert rc1 == -signal.SIGKILL
    assert rc == distributed.PEER_LOST_EXIT, err
    assert time.monotonic() - killed < 4 + 20, "stopped within the heartbeat timeout (and start-up of checks)"
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "process 1 of 2" in errors[0] and f"--resume {out}" in errors[0], err
    assert not list(out.rglob("*.tmp*")), "nothing half-written"
    assert not (out / "summary.json").exists()

    resume = ["--resume", str(out), "--no-video", "--no-plots", "-q"]
    done = _wait(_launch([resume, resume], cache_dir))
    assert [d[0] for d in done] == [0, 0], done
    assert not [x for x in done[1][1].splitlines() if not x.startswith("[Gloo]")], "process 1 prints nothing"
    _same_run(tiny_run[0], out, rounding=True)
    import json

    meta = json.loads((out / "run.json").read_text())
    assert meta["processes"]["processes"] == 2 and len(meta["devices"]) == 2
    assert meta["resumes"][0]["generation"] >= 2


@pytest.mark.parametrize(
    ("other", "named"),
    [(["--set", "ga.mutation_std=0.1"], "ga.mutation_std"), (["--engine", "mjx"], "engine")],
)
def test_processes_started_with_other_configs_are_refused_before_anything_is_written(
    other, named, cache_dir, tmp_path
):
    """Every process refuses, naming the field; an engine that differs too (its processes
    build other things before the agreement, and must still reach it)."""
    out = tmp_path / "run"
    base = [*TINY_TRAIN, "--out", str(out), "--no-video", "--no-plots", "-q"]
    results = _wait(_launch([base, [*base, *other]], cache_dir), timeout=120)
    for rc, _, err in results:
        assert rc == 2, err
        line = err.strip().splitlines()[-1]
        assert line.startswith("error: process 1 was started with another run") and named in line, err
    assert not out.exists()


def test_a_launcher_layout_is_detected_and_one_process_can_opt_out(monkeypatch):
    monkeypatch.setenv("SLURM_NTASKS", "4")
    monkeypatch.setenv("SLURM_PROCID", "2")
    monkeypatch.delenv("SLURM_STEP_ID", raising=False)
    assert distributed.Cluster.detect() is None, "an sbatch script itself is no task of srun"
    monkeypatch.setenv("SLURM_STEP_ID", "0")
    assert distributed.Cluster.detect(30.0) == distributed.Cluster(4, 2, timeout_s=30.0)
    from quadstep.cli import train as train_cli

    args = train_cli.build_parser().parse_args(["--num-processes", "1"])
    assert train_cli._cluster(args) == distributed.Cluster(num_processes=1)  # one process, not 4
    with pytest.raises(distributed.RunError, match="give seconds above"):
        distributed.Cluster(2, 0, "h:1", timeout_s=float("nan")).check()


@pytest.mark.parametrize("flags", [["--num-processes", "2"], ["--num-processes", "2", "--process-id", "2",
                                                                  "--coordinator", "localhost:1"]])  # fmt: skip
def test_a_bad_process_layout_is_refused_in_one_line(flags, cache_dir, tmp_path):
    p = run_cli("train", [*TINY_TRAIN, "--out", str(tmp_path / "run"), *flags], cache_dir)
    assert p.returncode == 2 and p.stderr.startswith("error: ") and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_a_coordinator_that_cannot_serve_or_answer_is_one_line_not_an_abort(cache_dir, tmp_path):
    """JAX itself aborts with a stack trace on both; quadstep checks the socket first."""
    with socket.socket() as taken:
        taken.bind(("", 0))
        taken.listen()
        busy = f"127.0.0.1:{taken.getsockname()[1]}"
        p = run_cli("train", [*TINY_TRAIN, "--out", str(tmp_path / "run"), "--num-processes", "2",
                              "--process-id", "0", "--coordinator", busy], cache_dir)  # fmt: skip
    assert p.returncode == 2 and p.stderr.startswith("error: ") and "is taken" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()
    code = (
        "from quadstep import distributed as d\n"
        f"d.initialize(d.Cluster(2, 1, '127.0.0.1:{_port()}', init_timeout_s=1))"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode != 0 and "no coordinator answered" in p.stderr and "Check failure" not in p.stderr


# slow (about 50 s: two fresh MJX compiles): the default suite keeps the layout covered by the
# native two-process test above and MJX's multi-device sharding by tests/test_sharding.py
@pytest.mark.slow
def test_two_mjx_processes_compute_the_generations_of_one_process_with_two_devices(
    tiny_evolver, cache_dir, tmp_path
):
    """MJX, the population x starts episodes split over 2 devices: one device in each of two
    processes (the train command) or two in this one (the session's compiled tiny_evolver,
    tiny_cfg and seed 0): every metric of every generation and the best genome are the same
    to the last bit. (Against one device they agree to float32 noise: test_sharding.)"""
    import jax
    import jax.numpy as jnp

    from quadstep.runs import rundir

    ev, mx, rep = tiny_evolver
    state = jax.device_put(ev.init(), rep)
    blocks = []
    for _ in range(2):
        state, m = ev.block(mx, state, jnp.int32(ev.cfg.ga.generations))
        blocks.append(jax.device_get(m))
    args = [
        "--population", "8", "--generations", "4", *TINY_SETS,
        "--seed", "0", "--engine", "mjx", "--no-video", "--no-plots", "-q", "--out", str(tmp_path / "two"),
    ]  # fmt: skip
    two = _wait(_launch([args, args], cache_dir))
    assert [t[0] for t in two] == [0, 0], two
    rows = list(csv.DictReader(open(tmp_path / "two" / "metrics.csv")))
    assert len(rows) == 4
    for j, row in enumerate(rows):
        m = blocks[j // 2]
        for f, v in m.row(j % 2).items():
            assert float(row[f]) == float(v), (j, f, row[f], v)
    history = rundir.read_history(tmp_path / "two")
    np.testing.assert_array_equal(history[-1][1], np.asarray(jax.device_get(state.best_genome)))
