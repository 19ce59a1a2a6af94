"""A read-only install: with no writable home (so no default cache directory) the native
engine compiles its controller in memory and the command runs; ``--cache-dir ''`` turns
every disk cache off, numba's too.  (Run as root, a chmod does not stop writes: the home
here is a path below a file, which no user can create.)"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import quadstep as qs
from quadstep import devices
from quadstep.engines import codegen

ROOT = Path(__file__).resolve().parent.parent


def test_no_disk_cache_means_no_kernel_directory(monkeypatch, tmp_path):
    monkeypatch.setattr(devices, "_CACHE_OFF", False)
    devices.enable_compilation_cache("")  # cache_dir='': no disk cache for any compiler
    assert devices.compilation_cache_off() and codegen.kernel_dir() is None
    monkeypatch.setattr(devices, "_CACHE_OFF", False)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("QUADSTEP_CACHE_DIR", str(blocker / "cache"))
    import jax

    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert codegen.kernel_dir() is None  # it cannot be made: compiled in memory
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_a_native_episode_runs_with_a_home_that_cannot_be_written(tiny_run, tmp_path, monkeypatch):
    """The default cache directory cannot be made: one warning, then the native engine's
    controller compiles in memory and the episode runs."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for name in ("QUADSTEP_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(blocker / "home"))
    with pytest.warns(UserWarning, match="compiling without a cache"):
        devices.enable_compilation_cache()
    assert codegen.kernel_dir() is None
    ep = qs.load(tiny_run[0]).episode(start=0, engine="native")
    assert ep.engine == "native" and np.isfinite(ep.summary.fitness)


@pytest.mark.slow  # the in-process tests above cover each part; this runs a real command whole
def test_a_native_evaluation_runs_with_every_disk_cache_off(tiny_run, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    env = {
        k: v for k, v in os.environ.items() if k not in ("QUADSTEP_CACHE_DIR", "XDG_CACHE_HOME", "XLA_FLAGS")
    }
    env.update(HOME=str(blocker / "home"))
    out = tmp_path / "ep"
    p = subprocess.run(
        [sys.executable, "-m", "quadstep.evaluate", str(tiny_run[0]), "--engine", "native",
         "--no-video", "--no-plots", "--out", str(out), "--cache-dir", ""],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    assert (out / "episode.json").is_file()
