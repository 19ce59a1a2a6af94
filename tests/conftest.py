"""Shared fixtures: tiny configs and the compiled functions built from them.

Two virtual CPU devices (set before jax is imported) so that the sharded path is
the one under test.  Compiled functions are session fixtures: each compiles once.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """A persistent compilation cache shared by the CLI subprocesses of this session."""
    d = os.environ.get("QUADSTEP_CACHE_DIR") or str(tmp_path_factory.mktemp("jax-cache"))
    os.environ["QUADSTEP_CACHE_DIR"] = d
    return d


@pytest.fixture(scope="session")
def tiny_cfg():
    from quadstep import config

    return config.replace(
        config.default_config(),
        {
            "ga.population": 8,
            "ga.generations": 4,
            "ga.generations_per_call": 2,
            "ga.elites": 2,
            "rollout.n_starts": 2,
            "rollout.episode_seconds": 1.0,
            "success.heldout_starts": 4,
        },
    )


@pytest.fixture(scope="session")
def tiny_world(tiny_cfg):
    from quadstep import world

    return world.load(tiny_cfg.world)


@pytest.fixture(scope="session")
def shardings():
    from quadstep import devices

    return devices.batch_shardings()


@pytest.fixture(scope="session")
def tiny_evolver(tiny_world, tiny_cfg, shardings):
    """(evolver, mx) for seed 0 on 2 devices."""
    import jax

    from quadstep import evolve
    from quadstep._mjx import mjx

    batch, rep = shardings
    ev = evolve.Evolver(tiny_world, tiny_cfg, seed=0, sharding=batch, replicated=rep)
    mx = jax.device_put(mjx.put_model(tiny_world.model), rep)
    return ev, mx, rep


@pytest.fixture(scope="session")
def tiny_analyser(tiny_world, tiny_cfg):
    """The MJX analysis path (record=True) for tiny_cfg, 4 starts, compiled once."""
    from quadstep import analysis

    return analysis.Analyser(tiny_world, tiny_cfg, n=4)
