"""Shared fixtures: tiny configs and the compiled functions built from them.

Two virtual CPU devices (set before jax is imported) so that the sharded path is
the one under test.  Compiled functions are session fixtures: each compiles once.
"""

import os

from quadstep import devices  # noqa: E402  (imports no jax)

os.environ["XLA_FLAGS"] = devices.xla_flags(2, os.environ.get("XLA_FLAGS", ""))
# The suite compiles far more than it runs (tiny shapes): XLA's backend optimisations off
# nearly halve an MJX rollout's compile (23 -> 13 s on 2 cores), its episodes the same bit
# for bit where compared (8 episodes of 5 steps).
# An environment variable, not a flag in XLA_FLAGS: the CLI tests' subprocesses inherit it
# where they drop XLA_FLAGS to set their own device count.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

TINY = {
    "ga.generations_per_call": 2,
    "ga.elites": 2,
    "rollout.n_starts": 2,
    "rollout.episode_seconds": 1.0,
    "success.heldout_starts": 4,
    # the end's champion choice runs each candidate from these starts in MJX (unoptimised
    # here): 8 rather than 32, a quarter of the analysis batch, in every tiny run
    "ga.champion_starts": 8,
    "ga.confirm_starts": 8,
    # the larger held-out set compiles an MJX batch of its own: tests/test_success.py's
    "success.robust_starts": 0,
}
"""The tiny runs' settings (with a population of 8): tiny_cfg and the CLI tests' runs share
them, so the session's compilation cache compiles each of their programs once."""
TINY_SETS = [arg for k, v in TINY.items() for arg in ("--set", f"{k}={v}")]
"""TINY as the CLI's ``--set`` arguments."""


HEAVY_FIRST = (
    "test_bench.py",
    "test_faults.py",
    "test_until_success.py",
    "test_curriculum.py",
    "test_distributed.py",
    "test_notebooks.py",
    "test_terrain.py",
    "test_engines.py",
    "test_bad_input.py",
    "test_train_cli.py",
)
"""The files of a minute or more, run first: pytest-xdist hands each worker a whole file
(``--dist loadfile``) as it becomes free, so the long ones first let the two workers
finish together."""


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """A persistent compilation cache shared by the CLI subprocesses of this session (and by
    every pytest-xdist worker of it: their base temporary directories share a parent)."""
    d = os.environ.get("QUADSTEP_CACHE_DIR")
    if not d:
        base = tmp_path_factory.getbasetemp()
        shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
        (shared / "jax-cache").mkdir(exist_ok=True)
        d = str(shared / "jax-cache")
    os.environ["QUADSTEP_CACHE_DIR"] = d
    return d


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(cache_dir):
    """The tests' own compiles use the session's cache too: each pytest-xdist worker compiles
    the shared fixtures (tiny_evolver, tiny_mjx, ...), and the second loads the first's;
    the native engine's generated kernels are kept beside it (``numba/``)."""
    from quadstep import devices

    devices.enable_compilation_cache(cache_dir)


@pytest.fixture(autouse=True)
def _cache_back_on(cache_dir):
    """A command line run in this process with ``--cache-dir ''`` turns every disk cache off
    for the process: the next test gets the session's cache back."""
    yield
    from quadstep import devices

    if devices.compilation_cache_off():
        devices.enable_compilation_cache(cache_dir)


@pytest.fixture(scope="session")
def tiny_cfg():
    from quadstep import config

    return config.replace(config.default_config(), {"ga.population": 8, "ga.generations": 4, **TINY})


@pytest.fixture(scope="session")
def tiny_world(tiny_cfg):
    from quadstep.model import world

    return world.load(tiny_cfg.world)


@pytest.fixture(scope="session")
def shardings():
    from quadstep import devices

    return devices.batch_shardings()


@pytest.fixture(scope="session")
def tiny_evolver(tiny_world, tiny_cfg, shardings):
    """(evolver, mx) for seed 0 on 2 devices."""
    import jax

    from quadstep._mjx import mjx
    from quadstep.evolve import generation as evolve

    batch, rep = shardings
    ev = evolve.Evolver(tiny_world, tiny_cfg, seed=0, sharding=batch, replicated=rep)
    mx = jax.device_put(mjx.put_model(tiny_world.model), rep)
    return ev, mx, rep


@pytest.fixture(scope="session")
def tiny_mjx(tiny_world, tiny_cfg):
    """The MJX engine recording one genome of tiny_cfg from up to 4 starts, compiled once."""
    from quadstep import engines

    return engines.make(tiny_world, tiny_cfg, 1, 4, name="mjx", record=True)


TINY_TRAIN = ["--population", "8", "--generations", "3", *TINY_SETS, "--seed", "3"]
"""The train CLI's tiny run (tiny_cfg's shapes; test_train_cli uses the same, so the
session's compilation cache compiles its generation block once)."""


def run_cli(module, args, cache_dir, **kw):
    """``python -m quadstep.<module> ARGS`` in a subprocess sharing the session's compilation
    cache; the CLI sets its own device count.  Returns the CompletedProcess."""
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, QUADSTEP_CACHE_DIR=cache_dir)
    env.pop("XLA_FLAGS", None)
    root = Path(__file__).resolve().parent.parent
    return subprocess.run(
        [sys.executable, "-m", f"quadstep.{module}", *args],
        cwd=kw.pop("cwd", root), env=env, capture_output=True, text=True, timeout=600, **kw,
    )  # fmt: skip


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, cache_dir):
    """A finished tiny training run, made once by the train CLI with a small video:
    (run_dir, CompletedProcess).  Evaluation, notebook and progress tests read it."""
    out = tmp_path_factory.mktemp("tiny-run") / "run"
    p = run_cli(
        "train",
        [*TINY_TRAIN, "--set", "video.width=160", "--set", "video.height=96", "--out", str(out)],
        cache_dir,
    )
    assert p.returncode == 0, p.stdout + p.stderr
    return out, p


# ----------------------------------------------------------------------------- helpers the test files share


def snapshot(d):
    """Every file under directory d, by its relative path, with its bytes: what a refused
    command must leave as it was."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (for a multi-process run's coordinator)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def in_process(main, args, capsys):
    """A command line's ``main(args)`` run in this process (no jax start-up), as a
    CompletedProcess: its exit code (argparse's SystemExit too), stdout and stderr."""
    import subprocess

    capsys.readouterr()
    try:
        rc = main(list(args))
    except SystemExit as e:  # argparse refused a flag's value (one line, as the rest)
        rc = e.code
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), rc, out, err)


def assert_one_error_line(rc, err, *fragments):
    """A refusal: exit 2 and one ``error:`` line holding every fragment."""
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for f in fragments:
        assert f in lines[0], (f, lines[0])
