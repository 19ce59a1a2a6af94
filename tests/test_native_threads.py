"""The native engine with the controller compiled into MuJoCo's threads: the NumPy engine's
episodes (the same equations, float64 against float32), each episode its own arithmetic
(no batch or chunk changes a bit), blow-ups and falls as there, and picked by
``rollout.native_controller``."""

import jax
import numpy as np
import pytest

from quadstep.core import ann, config, evolve, native_rollout, native_threads, rollout


def _batch(world, cfg, p, k, seed=0, std=None):
    a = cfg.ann if std is None else config.replace(cfg, {"ann.init_std": std}).ann
    genomes = np.asarray(ann.sample(a, jax.random.key(seed), p))
    starts = jax.tree.map(np.asarray, evolve.run_starts(world, cfg, seed, "training", 0))
    return genomes, jax.tree.map(lambda x: x[:k], starts)


def _same_outcomes(a, b):
    for f in ("reached", "fallen", "unstable", "crossed", "steps_to_goal", "foot_on_step", "steps_to_cross"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for f in rollout.Summary._fields:
        assert getattr(a, f).dtype == getattr(b, f).dtype and getattr(a, f).shape == getattr(b, f).shape, f


def test_the_threaded_engine_runs_the_numpy_engines_episodes(tiny_world, tiny_cfg):
    """1 s episodes of random genomes (some fall: a low tilt limit): the same outcomes, and
    fitness and distances within float32 rounding of the NumPy engine's."""
    cfg = config.replace(tiny_cfg, {"fitness.tilt_limit_deg": 30.0})
    p, k = 6, 2
    genomes, starts = _batch(tiny_world, cfg, p, k, seed=3, std=1.0)
    numpy_run = native_rollout.NativeRollout(tiny_world, cfg, p, k).run(genomes, starts)
    threads = native_threads.ThreadedRollout(tiny_world, cfg, p, k)
    run = threads.run(genomes, starts)
    assert numpy_run.fallen.any() and not numpy_run.fallen.all()
    _same_outcomes(run, numpy_run)
    np.testing.assert_allclose(run.fitness, numpy_run.fitness, rtol=1e-4)
    np.testing.assert_allclose(run.final_distance, numpy_run.final_distance, atol=1e-4)
    np.testing.assert_allclose(run.min_distance, numpy_run.min_distance, atol=1e-4)
    assert 0 < threads.stepped < p * k * rollout.n_steps(cfg)  # the fallen ones stopped


def test_no_chunk_or_batch_changes_a_bit(tiny_world, tiny_cfg):
    """Each episode's arithmetic is its own: one step a call or a whole episode a call, a
    genome alone or in its population, and a second run, are the same bit for bit."""
    p, k = 3, 2
    genomes, starts = _batch(tiny_world, tiny_cfg, p, k, seed=5)
    runs = [native_threads.ThreadedRollout(tiny_world, tiny_cfg, p, k, chunk=c) for c in (1, 25, 10_000)]
    outs = [r.run(genomes, starts) for r in runs] + [runs[1].run(genomes, starts)]
    alone = native_threads.ThreadedRollout(tiny_world, tiny_cfg, 1, k).run(genomes[1:2], starts)
    for out in outs[1:]:
        for f in rollout.Summary._fields:
            np.testing.assert_array_equal(getattr(out, f), getattr(outs[0], f), err_msg=f)
    for f in rollout.Summary._fields:
        np.testing.assert_array_equal(getattr(alone, f)[0], getattr(outs[0], f)[1], err_msg=f)


def test_blow_ups_and_falls_are_the_numpy_engines(tiny_world, tiny_cfg):
    """A 20 ms time step blows some episodes up (MuJoCo warns and resets them) and tips
    others over: the same ones in both engines, each blow-up scoring 0."""
    from quadstep.core import world as world_mod

    cfg = config.replace(tiny_cfg, {"world.timestep": 0.02, "rollout.episode_seconds": 3.0})
    world = world_mod.load(cfg.world)
    p, k = 8, 2
    genomes, starts = _batch(world, cfg, p, k, seed=0, std=2.0)
    a = native_rollout.NativeRollout(world, cfg, p, k).run(genomes, starts)
    b = native_threads.ThreadedRollout(world, cfg, p, k).run(genomes, starts)
    assert a.unstable.any() and not a.unstable.all() and a.fallen.any()
    np.testing.assert_array_equal(b.unstable, a.unstable)
    np.testing.assert_array_equal(b.fallen, a.fallen)
    assert (b.fitness[b.unstable] == 0).all()


def test_native_controller_picks_the_engine(tiny_world, tiny_cfg):
    """auto: threads for the paper's inputs, NumPy for the optional ones (only it runs them);
    threads with optional inputs is a clear config error; an old run's config is NumPy's."""
    assert native_threads.chosen(tiny_cfg) and tiny_cfg.rollout.native_controller == "auto"
    assert isinstance(native_rollout.make(tiny_world, tiny_cfg, 1, 1), native_threads.ThreadedRollout)
    sensing = config.replace(tiny_cfg, {"ann.inputs": "pitch"})
    assert not native_threads.chosen(sensing)
    numpy_cfg = config.replace(tiny_cfg, {"rollout.native_controller": "numpy"})
    assert isinstance(native_rollout.make(tiny_world, numpy_cfg, 1, 1), native_rollout.NativeRollout)
    with pytest.raises(config.ConfigError, match="native_controller='threads' runs the paper's seven"):
        config.validate(
            config.replace(tiny_cfg, {"ann.inputs": "pitch", "rollout.native_controller": "threads"})
        )
    with pytest.raises(config.ConfigError, match="choose one of auto, threads, numpy"):
        config.validate(config.replace(tiny_cfg, {"rollout.native_controller": "gpu"}))
    with pytest.raises(ValueError, match="use 'numpy'"):
        native_threads.ThreadedRollout(tiny_world, sensing, 1, 1)
    saved = config.to_dict(tiny_cfg)
    del saved["rollout"]["native_controller"]
    assert config.from_saved_dict(saved).rollout.native_controller == "numpy"


def test_the_mjdata_layout_is_found():
    """The fields the callback reads, at the offsets found, in a third MjData; a model whose
    data lacks one is refused by name."""
    import ctypes

    import mujoco

    from quadstep.core import _mjdata_layout
    from quadstep.core import world as world_mod

    model = world_mod.load(nuserdata=3).model
    off = _mjdata_layout.offsets(model)
    d = mujoco.MjData(model)
    for name in _mjdata_layout.ARRAYS:
        assert (
            ctypes.c_uint64.from_address(d._address + getattr(off, name)).value
            == getattr(d, name).ctypes.data
        )
    with pytest.raises(ValueError, match="no userdata"):
        _mjdata_layout.offsets(world_mod.load().model)


def test_drawn_terrains_are_the_numpy_engines_and_the_world_comes_back(tiny_world, tiny_cfg):
    """Each episode on its own drawn step (its height in the model, its face in the rules):
    the NumPy engine's outcomes; the next batch on the world's own terrain is a fresh one's."""
    from quadstep.core import world as world_mod

    cfg = config.replace(tiny_cfg, {"rollout.random_terrain": True, "rollout.episode_seconds": 2.0})
    w = world_mod.load(cfg.world)
    drawn = jax.tree.map(np.asarray, rollout.sample_starts(w, cfg, jax.random.key(5), 3))
    genomes, _ = _batch(w, cfg, 2, 3, seed=7)
    engine = native_threads.ThreadedRollout(w, cfg, 2, 3)
    a = engine.run(genomes, drawn)
    b = native_rollout.NativeRollout(w, cfg, 2, 3).run(genomes, drawn)
    _same_outcomes(a, b)
    np.testing.assert_allclose(a.fitness, b.fitness, rtol=1e-4)
    assert np.ptp(drawn.terrain.face_x) > 0.01
    plain = rollout.Start(drawn.qpos, drawn.cpg)
    again, fresh = (
        engine.run(genomes, plain),
        native_threads.ThreadedRollout(w, cfg, 2, 3).run(genomes, plain),
    )
    for f in rollout.Summary._fields:
        np.testing.assert_array_equal(getattr(again, f), getattr(fresh, f), err_msg=f)


def test_an_arrival_earns_the_cap_to_the_end_as_in_the_numpy_engine():
    """Walkers near the prior on a near goal over a low step: some arrive (at the same
    steps in both engines) and, with at_goal="end", earn the cap for every step left."""
    from quadstep.core import world as world_mod

    near = {"world.step_x": 0.31, "world.goal_x": 0.6, "world.step_height_ratio": 0.05}
    cfg = config.replace(
        config.default_config(), {**near, "rollout.episode_seconds": 3.0, "rollout.n_starts": 2}
    )
    w = world_mod.load(cfg.world)
    rng = np.random.default_rng(0)
    mean = np.asarray(ann.prior_mean(cfg.ann), np.float32)
    genomes = np.stack(
        [mean + s * rng.standard_normal(mean.shape).astype(np.float32) for s in (0, 0.1, 0.1, 0.3)]
    )
    starts = jax.tree.map(lambda a: np.asarray(a)[:2], evolve.run_starts(w, cfg, 0, "training", 0))
    a = native_rollout.NativeRollout(w, cfg, 4, 2).run(genomes, starts)
    b = native_threads.ThreadedRollout(w, cfg, 4, 2).run(genomes, starts)
    assert a.reached.any() and not a.reached.all()
    _same_outcomes(b, a)
    np.testing.assert_allclose(b.fitness, a.fitness, rtol=1e-4)
    steps, cap = rollout.n_steps(cfg), cfg.fitness.cap
    assert (b.fitness[b.reached] > cap * (steps - b.steps_to_goal[b.reached]) - 1e-3).all()
