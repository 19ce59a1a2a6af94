"""The engines: MJX (float32) and native MuJoCo (float64, the model's step compiled into its
threads) run the same model's episodes; a native episode does not depend on its batch.

Physics first (the same MJCF and solver in both), then closed-loop episodes of the same
controller and rules: the training solver's unconverged contacts part the engines within
a second, so those are compared at their start and in outcome; with a converged solver
they stay together over a whole walk to the goal.  Last, a champion a run evolved (kept in
``docs/data/champion``) walks its whole 15 s episodes to the goal in each engine and in
the native loop with the model's JAX source in place of its compiled kernel.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import mujoco.batch
import numpy as np
import pytest

from quadstep import config, engines
from quadstep._mjx import mjx
from quadstep.engines import _mjdata
from quadstep.engines import native_kernels as nk
from quadstep.evolve import generation as evolve
from quadstep.model import ann, cpg, rollout, rules
from quadstep.model import world as world_mod

T_OPEN = 100
CHAMPION = Path(__file__).resolve().parent.parent / "docs" / "data" / "champion"


def _controls(model, n, steps, seed=0):
    """Smooth open-loop servo targets (n, steps, nu), inside the actuator ranges."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * model.opt.timestep
    phase = rng.uniform(0, 2 * np.pi, (n, 1, model.nu))
    lo, hi = model.actuator_ctrlrange.T
    return np.clip(0.6 * np.sin(2 * np.pi * t[None, :, None] + phase), lo, hi)


def _native_open_loop(model, qpos0, ctrl):
    b = mujoco.batch.Batch(model, len(qpos0), nthread=2)
    b.bind("qpos")[:] = qpos0
    spec = int(mujoco.mjtState.mjSTATE_CTRL)
    return b.rollout(ctrl.shape[1], control=ctrl, control_spec=spec, record=("qpos",))["qpos"]


def _mjx_open_loop(model, qpos0, ctrl):
    mx = mjx.put_model(model)

    def one(q0, c):
        def body(d, u):
            d = mjx.step(mx, d.replace(ctrl=u))
            return d, d.qpos

        return jax.lax.scan(body, mjx.make_data(mx).replace(qpos=q0), c)[1]

    f = jax.jit(jax.vmap(one))
    return np.asarray(f(jnp.asarray(qpos0, jnp.float32), jnp.asarray(ctrl, jnp.float32)))


def _torso_error(model, z0):
    """Max |torso position| difference (m) per step, MJX vs native, from the same states and controls."""
    qpos0 = np.tile(model.qpos0, (len(z0), 1))
    qpos0[:, 2] = z0
    ctrl = _controls(model, len(z0), T_OPEN)
    qn, qm = _native_open_loop(model, qpos0, ctrl), _mjx_open_loop(model, qpos0, ctrl)
    return np.abs(qn[..., :3] - qm[..., :3]).max(axis=2), np.abs(qn[..., 3:7] - qm[..., 3:7]).max(axis=2), qn


def test_same_physics_in_the_air_and_on_the_floor_with_the_training_solver(tiny_world):
    """Training settings (1 solver iteration): identical without contact; with contact the
    unconverged solvers differ, by < 1 cm over the first 20 steps (0.2 s)."""
    model = tiny_world.model
    high = 6.0  # falls 4.9 m in the 1 s: the feet never reach the floor
    pos_err, quat_err, qn = _torso_error(model, [high, high, model.qpos0[2], model.qpos0[2]])
    assert qn[:2, :, 2].min() > 1.0, "the contact-free case touched the floor"
    assert pos_err[:2].max() < 1e-5, pos_err[:2].max()
    assert quat_err[:2].max() < 1e-5, quat_err[:2].max()
    assert pos_err[2:, :20].max() < 1e-2, pos_err[2:, :20].max()


def test_same_physics_with_contact_once_the_solver_converges():
    """With 4 solver / 8 line-search iterations both engines converge: torso within 0.1 mm for 1 s."""
    w = world_mod.load(world_mod.WorldConfig(iterations=4, ls_iterations=8))
    pos_err, quat_err, qn = _torso_error(w.model, [w.model.qpos0[2]] * 2)
    assert qn[:, :, 2].min() < w.model.qpos0[2] - 0.01, "the feet should have loaded the floor"
    assert pos_err.max() < 1e-4, pos_err.max()
    assert quat_err.max() < 1e-4, quat_err.max()


@pytest.fixture(scope="module")
def starts(tiny_world, tiny_cfg):
    """3 random starts and one upside down (fallen from step 0)."""
    s = rollout.sample_starts(tiny_world, tiny_cfg, jax.random.key(7), 4)
    flipped = jnp.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x
    return s._replace(qpos=s.qpos.at[3, 3:7].set(flipped).at[3, 2].set(0.3))


@pytest.fixture(scope="module")
def both(tiny_world, tiny_cfg, tiny_mjx, starts):
    """The prior genome's recorded episodes from ``starts``: (native, MJX)."""
    genome = ann.prior_mean(tiny_cfg.ann)
    nat = engines.make(tiny_world, tiny_cfg, 1, 4, name="native", record=True, nthread=2)
    return nat.evaluate(genome, starts), tiny_mjx.evaluate(genome, starts)


def test_both_engines_give_the_same_fields_and_shapes(both):
    n, m = both
    for tree_n, tree_m in ((n.summary, m.summary), (n.trajectory, m.trajectory)):
        assert tree_n._fields == tree_m._fields
        for f in tree_n._fields:
            a, b = getattr(tree_n, f), getattr(tree_m, f)
            assert a.shape == b.shape and a.dtype.kind == b.dtype.kind, f


def _swings(contact: np.ndarray) -> np.ndarray:
    """(..., T, 4) foot contacts -> (..., 4) lift-offs: steps where a foot that touched leaves."""
    return (contact[..., :-1, :] & ~contact[..., 1:, :]).sum(axis=-2)


def test_native_and_mjx_episodes_agree(both):
    """Training solver (1 iteration): the same controller and rules, but the unconverged
    contact solvers of float32 MJX and float64 native part ways within a second, so only
    the start of the episode and the coarse outcome are compared here; the tight
    closed-loop comparison is on the converged solver (``course`` below)."""
    n, m = both
    # the same sensors at step 0 give the same ANN, CPG and targets
    np.testing.assert_allclose(n.trajectory.ctrl[:, 0], m.trajectory.ctrl[:, 0], atol=1e-6)
    # torso paths: within 0.5 mm over the first 10 steps, 5 mm over the first 20; then they part
    drift = np.linalg.norm(n.trajectory.pos[:3] - m.trajectory.pos[:3], axis=-1)
    assert drift[:, :10].max() < 5e-4, drift[:, :10].max()
    assert drift[:, :20].max() < 5e-3, drift[:, :20].max()
    np.testing.assert_allclose(n.summary.fitness[:3], m.summary.fitness[:3], rtol=0.02)
    for f in ("reached", "fallen", "unstable", "crossed"):
        np.testing.assert_array_equal(getattr(n.summary, f), getattr(m.summary, f), err_msg=f)
    # every foot swings in both engines, and their contacts are seen at the same steps, mostly
    for ev in (n, m):
        cf = ev.trajectory.contact_floor[:3]
        assert (_swings(cf) >= 1).all() and ((~cf).sum(axis=1) >= 10).all() and (cf.sum(axis=1) >= 10).all()
    cf_n, cf_m = n.trajectory.contact_floor[:3], m.trajectory.contact_floor[:3]
    assert (cf_n[:, :20] == cf_m[:, :20]).mean() > 0.95
    assert (cf_n == cf_m).mean() > 0.8


def test_an_upside_down_start_has_fallen_in_both_engines(both):
    for ev in both:
        assert ev.summary.fallen[3] and not ev.summary.reached[3]
        assert ev.summary.fitness[3] == 0.0
        assert not ev.trajectory.active[3].any()
        assert ev.summary.fitness[:3].min() > 0


COURSE = {
    # a short course the prior genome walks to the goal of in under 5 s: the step 0.31 m
    # ahead and 1 cm high, the goal 0.54 m beyond it (crossed before reached)
    "world.step_x": 0.31,
    "world.step_height_ratio": 0.05,
    "world.goal_x": 0.85,
    # a converged contact solver: then float32 MJX and float64 native stay together
    "world.iterations": 4,
    "world.ls_iterations": 8,
    "rollout.episode_seconds": 5.0,
}


@pytest.fixture(scope="module")
def course():
    """The prior genome on COURSE from two starts it reaches the goal from, in both engines:
    (native Evaluation, MJX Evaluation, config)."""
    cfg = config.replace(config.default_config(), COURSE)
    w = world_mod.load(cfg.world)
    s = rollout.sample_starts(w, cfg, jax.random.key(7), 4)
    s = jax.tree.map(lambda x: x[jnp.array([1, 3])], s)
    genome = ann.prior_mean(cfg.ann)
    mjx_ev = engines.make(w, cfg, 1, 2, name="mjx", record=True).evaluate(genome, s)
    nat_ev = engines.make(w, cfg, 1, 2, name="native", record=True, nthread=2).evaluate(genome, s)
    return nat_ev, mjx_ev, cfg


def test_both_engines_walk_the_course_and_report_the_same_success(course):
    n, m, cfg = course
    for ev in (n, m):
        s = ev.summary
        assert s.reached.all() and s.crossed.all(), (s.reached, s.crossed, s.final_distance)
        assert not s.fallen.any() and not s.unstable.any()
        assert ev.success.all()
        assert (s.foot_on_step >= 0).all() and (s.steps_to_cross < s.steps_to_goal).all()
    # the same outcomes, at the same steps (within a step or two: the float32 / float64
    # engines part by a few mm while the hind legs climb)
    np.testing.assert_allclose(n.summary.steps_to_goal, m.summary.steps_to_goal, atol=2)
    np.testing.assert_allclose(n.summary.foot_on_step, m.summary.foot_on_step, atol=3)
    np.testing.assert_allclose(n.summary.fitness, m.summary.fitness, rtol=0.02)
    np.testing.assert_allclose(n.summary.final_distance, m.summary.final_distance, atol=3e-3)
    # both end the episode at the arrival, which earns the cap for every step left
    steps = rollout.n_steps(cfg)
    for ev in (n, m):
        for k, t in enumerate(ev.summary.steps_to_goal):
            assert ev.trajectory.active[k, : t + 1].all() and not ev.trajectory.active[k, t + 1 :].any()
            assert ev.trajectory.reward[k, t] == cfg.fitness.cap * (steps - t)
            assert not ev.trajectory.reward[k, t + 1 :].any()


def test_both_engines_swing_every_foot_and_stay_together_over_the_course(course):
    n, m, _ = course
    for ev in (n, m):
        touch = ev.trajectory.contact_floor | ev.trajectory.contact_step
        assert (_swings(touch) >= 10).all(), _swings(touch)
        assert ((~touch).sum(axis=1) >= 100).all() and (touch.sum(axis=1) >= 100).all()
    # the torso, at every step: within 0.1 mm over the walk to the step (3 s), within 1 cm
    # over the whole episode up to the arrival (it walks 0.7 m; the hind legs' climb
    # amplifies float32 rounding)
    drift = np.linalg.norm(n.trajectory.pos - m.trajectory.pos, axis=-1)
    assert drift[:, :300].max() < 1e-4, drift[:, :300].max()
    running = n.trajectory.active | m.trajectory.active
    assert np.where(running, drift, 0.0).max() < 1e-2, np.where(running, drift, 0.0).max()
    for f in ("contact_floor", "contact_step"):
        agree = (getattr(n.trajectory, f) == getattr(m.trajectory, f)).mean()
        assert agree > 0.97, (f, agree)


def _batch(world, cfg, p, k, seed=0, std=None):
    a = cfg.ann if std is None else config.replace(cfg, {"ann.init_std": std}).ann
    genomes = np.asarray(ann.sample(a, jax.random.key(seed), p))
    starts = jax.tree.map(np.asarray, rollout.run_starts(world, cfg, seed, "training", 0))
    return genomes, jax.tree.map(lambda x: x[:k], starts)


def test_no_chunk_thread_batch_or_second_run_changes_a_bit(tiny_world, tiny_cfg, monkeypatch):
    """Each native episode's arithmetic is its own: one step a call or the whole episode a
    call, one thread or two, a genome alone or padded into a larger batch, and a second run
    of the same batch are the same bit for bit."""
    from quadstep.engines import native

    p, k = 3, 2
    genomes, starts = _batch(tiny_world, tiny_cfg, p, k, seed=5)
    outs = []
    for chunk, threads in ((25, 2), (1, 1), (10_000, 2)):
        monkeypatch.setattr(native, "CHUNK", chunk)
        outs.append(
            engines.make(tiny_world, tiny_cfg, p, k, name="native", nthread=threads).run(genomes, starts)
        )
    padded = engines.make(tiny_world, tiny_cfg, p + 2, k + 1, name="native")
    outs += [padded.run(genomes, starts), padded.run(genomes, starts)]
    alone = engines.make(tiny_world, tiny_cfg, 1, k, name="native").run(genomes[1:2], starts)
    for out in outs[1:]:
        for f in rules.Summary._fields:
            np.testing.assert_array_equal(getattr(out.summary, f), getattr(outs[0].summary, f), err_msg=f)
    for f in rules.Summary._fields:
        np.testing.assert_array_equal(getattr(alone.summary, f)[0], getattr(outs[0].summary, f)[1], err_msg=f)


def test_stepping_only_running_episodes_changes_no_summary(tiny_world, tiny_cfg):
    """freeze (the default) skips the physics of fallen or arrived episodes: the same
    summary, bit for bit, as stepping every episode to the end, for fewer episode-steps.
    (A low tilt limit makes most of these random genomes fall early.)"""
    from quadstep.engines import native

    cfg = config.replace(tiny_cfg, {"fitness.tilt_limit_deg": 10.0, "rollout.episode_seconds": 2.0})
    p, k = 4, 2
    genomes, starts = _batch(tiny_world, cfg, p, k, seed=4)
    every = native.NativeEngine(tiny_world, cfg, p, k, freeze=False)
    running = native.NativeEngine(tiny_world, cfg, p, k)
    a, b = every.run(genomes, starts).summary, running.run(genomes, starts).summary
    assert a.fallen.any()
    for f in rules.Summary._fields:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert every.stepped == p * k * rollout.n_steps(cfg) > running.stepped > 0


def test_blow_ups_are_unstable_episodes_that_score_zero(tiny_world, tiny_cfg):
    """A 20 ms time step blows some episodes up (MuJoCo warns and resets them, or the rules'
    bounds catch them first) and tips others over: each blow-up unstable, scoring 0, and a
    blown-up episode recorded to its last good step."""
    cfg = config.replace(tiny_cfg, {"world.timestep": 0.02, "rollout.episode_seconds": 3.0})
    world = world_mod.load(cfg.world)
    p, k = 8, 2
    genomes, starts = _batch(world, cfg, p, k, seed=0, std=2.0)
    s = engines.make(world, cfg, p, k, name="native").run(genomes, starts).summary
    assert s.unstable.any() and not s.unstable.all() and s.fallen.any()
    assert (s.fitness[s.unstable] == 0).all() and not (s.unstable & s.fallen).any()
    i, j = np.argwhere(s.unstable)[0]
    rec = engines.make(world, cfg, 1, k, name="native", record=True).evaluate(genomes[i], starts)
    assert rec.summary.unstable[j] and np.isfinite(rec.trajectory.qpos[j]).all()


def test_drawn_terrains_are_each_episodes_own_and_the_world_comes_back(tiny_world, tiny_cfg):
    """Each episode on its own drawn step: the episode the native engine runs on that
    terrain's own compiled world; the next batch on the world's own terrain is a fresh one's."""
    from quadstep.engines import native
    from quadstep.model import terrain

    cfg = config.replace(tiny_cfg, {"rollout.random_terrain": True, "rollout.episode_seconds": 2.0})
    w = world_mod.load(cfg.world)
    drawn = jax.tree.map(np.asarray, rollout.sample_starts(w, cfg, jax.random.key(5), 3))
    genomes, _ = _batch(w, cfg, 2, 3, seed=7)
    engine = engines.make(w, cfg, 2, 3, name="native")
    a = engine.run(genomes, drawn).summary
    assert np.ptp(drawn.terrain.face_x) > 0.01
    for j in range(3):  # start j on its own world: the same episode
        own = jax.tree.map(lambda x, j=j: x[j], drawn.terrain)
        plain_cfg = config.replace(cfg, {"rollout.random_terrain": False})
        plain_cfg = plain_cfg.replace(
            **{"world.step_height_ratio": float(own.ratio), "world.step_x": float(own.face_x)}
        )
        wj = world_mod.load(terrain.alone(cfg.world, own))
        one = jax.tree.map(lambda x, j=j: x[j : j + 1], rollout.Start(drawn.qpos, drawn.cpg))
        b = engines.make(wj, plain_cfg, 2, 1, name="native").run(genomes, one).summary
        for f in ("reached", "fallen", "crossed", "steps_to_goal", "foot_on_step"):
            np.testing.assert_array_equal(getattr(a, f)[:, j], getattr(b, f)[:, 0], err_msg=f)
        np.testing.assert_allclose(a.fitness[:, j], b.fitness[:, 0], rtol=1e-5)
    plain = rollout.Start(drawn.qpos, drawn.cpg)  # the world's own terrain
    again = engine.run(genomes, plain).summary
    fresh = native.NativeEngine(w, cfg, 2, 3).run(genomes, plain).summary
    for f in rules.Summary._fields:
        np.testing.assert_array_equal(getattr(again, f), getattr(fresh, f), err_msg=f)


def test_every_option_runs_natively(tiny_world, tiny_cfg):
    """The optional ANN inputs on drawn terrains, stairs, a slope, at_goal="continue": the
    native engine runs each itself (nothing refused, nothing routed to another path); its
    kernels against their source for these options: ``test_native_kernels``."""
    from quadstep.engines import native

    cases = [
        {"ann.inputs": "pitch,contacts,ground_ahead", "rollout.random_terrain": True},
        {"world.terrain": "stairs", "world.goal_x": 1.6},
        {"world.terrain": "slope", "world.step_x": 1.0, "world.goal_x": 1.5, "fitness.at_goal": "continue"},
    ]
    for updates in cases:
        cfg = config.replace(tiny_cfg, {**updates, "rollout.episode_seconds": 0.5})
        w = world_mod.load(cfg.world)
        genomes, starts = _batch(w, cfg, 1, 2, seed=1)
        eng = engines.make(w, cfg, 1, 2, record=True)
        assert type(eng) is native.NativeEngine, updates
        ev = eng.evaluate(genomes[0], starts)
        assert np.isfinite(ev.summary.fitness).all() and (ev.summary.fitness > 0).all(), updates
        assert np.ptp(ev.trajectory.ctrl, axis=1).min() > 0, updates  # the controller ran


def test_the_evolver_trains_with_the_native_engine(tiny_world, tiny_cfg):
    """The jitted generation with the native episodes: its population's fitness is the
    engine's own score of the asked genomes."""
    ev = evolve.Evolver(tiny_world, tiny_cfg, seed=0, engine="native")
    assert ev.engine == "native" and ev.model() is None
    state, m = ev.block(None, ev.init(), np.int32(2))
    assert int(state.generation) == 2 and np.isfinite(np.asarray(m.best)).all()
    genomes = np.asarray(ev.init().strategy.population)
    starts = jax.tree.map(np.asarray, ev.starts(0))
    direct = engines.make(tiny_world, tiny_cfg, len(genomes), tiny_cfg.rollout.n_starts, name="native")
    fit = rollout.aggregate(tiny_cfg, jnp.asarray(direct.run(genomes, starts).summary.fitness))
    assert float(m.best[0]) == float(jnp.max(fit))


def test_engines_are_named_in_one_place(tiny_world, tiny_cfg):
    with pytest.raises(ValueError, match="rollout.engine='warp'"):
        rollout.RolloutConfig(engine="warp").check()
    assert engines.resolve("auto") == "native"  # these tests run on a CPU
    with pytest.raises(ValueError, match="choose one of mjx, native"):
        engines.make(tiny_world, tiny_cfg, name="warp")
    with pytest.raises(config.ConfigError, match="native_controller' no longer exists"):
        config.replace(tiny_cfg, {"rollout.native_controller": "numpy"})
    saved = config.to_dict(tiny_cfg)
    saved["rollout"]["native_controller"] = "threads"  # a run saved before: read without it
    assert config.from_saved_dict(saved) == tiny_cfg


def test_bad_batches_say_what_to_pass(tiny_world, tiny_cfg, starts):
    eng = engines.make(tiny_world, tiny_cfg, 2, 4, name="native")
    with pytest.raises(ValueError, match=r"runs \(P, 400\) with 1 <= P <= 2"):
        eng.run(np.zeros((3, 400)), starts)
    with pytest.raises(ValueError, match="K <= 4 starts"):
        eng.run(np.zeros((1, 400)), jax.tree.map(lambda a: jnp.concatenate([a, a]), starts))
    with pytest.raises(ValueError, match="at least one of each"):
        engines.make(tiny_world, tiny_cfg, 0, 4, name="native")


def test_the_mjdata_layout_is_found():
    """The fields the callback reads, at the offsets found, in a third MjData with contacts;
    a model whose data lacks one is refused by name."""
    import ctypes

    model = world_mod.load(nuserdata=nk.USERDATA).model
    off, con = _mjdata.offsets(model)
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    d.qpos[2] -= 0.05
    mujoco.mj_forward(model, d)
    for name in _mjdata.ARRAYS:
        assert (
            ctypes.c_uint64.from_address(d._address + getattr(off, name)).value
            == getattr(d, name).ctypes.data
        )
    assert ctypes.c_int32.from_address(d._address + off.ncon).value == d.ncon > 0
    base = ctypes.c_uint64.from_address(d._address + off.contact).value
    assert base == d.contact.dist.ctypes.data
    assert ctypes.c_double.from_address(base + con.stride + con.dist).value == d.contact.dist[1]
    assert ctypes.c_int32.from_address(base + con.stride + con.geom + 4).value == d.contact.geom[1, 1]
    with pytest.raises(ValueError, match="no userdata"):
        _mjdata.offsets(world_mod.load().model)


def _oracle(world, cfg, genome, starts):
    """The native loop with the model's JAX source in place of its compiled kernels: one
    ``mujoco.MjData`` per episode, ``mj_step1`` (to the point where MuJoCo calls the control
    callback), the source of the callback's contact reading and step (jitted, float64),
    ``mj_step2``; the host's check of the last step and the summary from their sources too.
    (summary fields (K,), qpos (K, T, nq))."""
    spec = nk.build(world, cfg).spec
    lay, model = spec.row, spec.model
    with jax.enable_x64(True):
        step, contact = jax.jit(nk._native_step(spec)), jax.jit(nk._contact(spec))
    m = world_mod.load(world.cfg).model
    steps, k = rollout.n_steps(cfg), int(np.shape(starts.qpos)[0])
    at_feet, at_contact = nk.leaf_offset(lay, "feet"), nk.leaf_offset(lay, "contact")
    cpgs = cpg.CPGState(np.asarray(starts.cpg.x, np.float64), np.asarray(starts.cpg.v, np.float64))
    rows = nk.initial_rows(spec, cpgs, np.repeat(np.asarray(genome, np.float64)[None], k, axis=0), steps)
    qpos_rec = np.zeros((k, steps, m.nq))
    with jax.enable_x64(True):
        for e in range(k):
            d = mujoco.MjData(m)
            d.qpos[:] = np.asarray(starts.qpos[e], np.float64)
            mujoco.mj_forward(m, d)
            row = rows[e]
            for i in range(steps):
                mujoco.mj_step1(m, d)
                feet = np.zeros(12)
                for c in range(d.ncon):
                    row[at_contact : at_contact + 4] = (
                        *d.contact.geom[c],
                        d.contact.dist[c],
                        d.contact.pos[c, 2],
                    )
                    feet = np.maximum(feet, np.asarray(contact(row)[0]))
                row[at_feet : at_feet + 12] = feet
                qpos_rec[e, i] = d.qpos
                new, ctrl, _ = step(
                    row, d.sensordata.copy(), d.site_xpos.reshape(-1).copy(), d.qpos.copy(), d.qvel.copy()
                )
                row = np.array(new)
                d.ctrl[:] = ctrl
                mujoco.mj_step2(m, d)
            r = lay.unpack(jnp.asarray(row))
            blew = (r.step >= r.steps) & ~rules.sane(jnp.asarray(d.qpos), jnp.asarray(d.qvel))
            rows[e] = np.asarray(lay.pack(r._replace(state=model.mark_unstable(r.state, blew))))
        summary = jax.vmap(lambda r: model.summary(lay.unpack(r).state))(jnp.asarray(rows))
    return jax.tree.map(np.asarray, summary), qpos_rec


def test_a_stored_champion_arrives_in_every_engine():
    """A champion a run of the default config evolved (seed 0, ``docs/data/champion``) walks
    over the step to the goal from four held-out starts, whole 15 s episodes, in MJX, in the
    native engine and in the native loop run by the model's JAX source (the kernels' oracle).

    The compiled kernels and their source agree to float64 rounding over the whole episode
    (qpos within 1e-6, arrivals at the same step).  MJX's float32 physics with the training
    solver parts from the native engine's within a second (above), and arrives too, at its
    own time (up to 2 s apart here)."""
    cfg = config.load_saved(CHAMPION / "config.json")
    genome = np.load(CHAMPION / "best.npz")["genome"]
    seed = int(np.load(CHAMPION / "best.npz")["seed"])
    world = world_mod.load(cfg.world)
    starts = jax.tree.map(lambda a: np.asarray(a)[:4], rollout.run_starts(world, cfg, seed, "heldout"))
    nat = engines.make(world, cfg, 1, 4, name="native", record=True).evaluate(genome, starts)
    mj = engines.make(world, cfg, 1, 4, name="mjx", record=True).evaluate(genome, starts)
    oracle, qpos = _oracle(world, cfg, genome, starts)
    for name, s in (("native", nat.summary), ("mjx", mj.summary), ("source", oracle)):
        assert (s.reached & s.crossed & ~s.fallen & ~s.unstable).all(), (name, s)
    for f in ("reached", "crossed", "steps_to_goal", "steps_to_cross", "foot_on_step"):
        np.testing.assert_array_equal(getattr(nat.summary, f), getattr(oracle, f), err_msg=f)
    np.testing.assert_allclose(nat.summary.fitness, oracle.fitness, rtol=1e-6)
    np.testing.assert_allclose(nat.trajectory.qpos, qpos, atol=1e-6)
