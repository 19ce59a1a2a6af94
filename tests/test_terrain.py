"""Terrain: the builder, terrains drawn per episode in both engines, their keys, the inputs."""

import dataclasses
import math

import jax
import mujoco
import numpy as np
import pytest

from quadstep import config, engines
from quadstep import constants as C
from quadstep.errors import ConfigError, RunError
from quadstep.model import ann, controller, rollout, rules, success, terrain
from quadstep.model import world as world_mod

STAIRS = {"world.terrain": "stairs", "world.goal_x": 1.6}
SLOPE = {"world.terrain": "slope", "world.step_x": 1.0, "world.goal_x": 1.5}
KINDS = [("step", {}), ("stairs", STAIRS), ("slope", SLOPE)]


def _cfg(updates=None, **kw):
    return config.replace(config.default_config(), {**(updates or {}), **kw})


def _ray_height(w, x, y=0.5):
    """The ground's height under (x, y), by a ray cast down on the compiled model."""
    d = mujoco.MjData(w.model)
    mujoco.mj_forward(w.model, d)
    geom = np.zeros(1, np.int32)
    return 2.0 - mujoco.mj_ray(w.model, d, np.array([x, y, 2.0]), np.array([0, 0, -1.0]), None, 1, -1, geom)


@pytest.mark.parametrize("kind,updates", KINDS)
def test_the_goal_is_on_the_top_and_the_layout_is_the_compiled_model(kind, updates):
    cfg = _cfg(updates)
    w = world_mod.load(cfg.world)
    m = w.model
    top = w.terrain_geoms[-1]
    assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, top) == C.STEP_GEOM
    assert w.step_height == pytest.approx(m.geom_pos[top, 2] + m.geom_size[top, 2])
    assert w.goal[2] == w.step_height
    assert m.geom_pos[top, 0] - m.geom_size[top, 0] < w.goal[0] < m.geom_pos[top, 0] + m.geom_size[top, 0]
    assert _ray_height(w, w.goal[0]) == pytest.approx(w.step_height)
    # every terrain box has a contact pair with every foot
    pairs = {frozenset((int(a), int(b))) for a, b in zip(m.pair_geom1, m.pair_geom2, strict=True)}
    assert {frozenset((int(f), int(g))) for f in w.foot_geoms for g in w.terrain_geoms} <= pairs
    # what a drawn terrain relies on: the fields computed for the config's own terrain are
    # the compiled ones, bit for bit
    own = terrain.TerrainParams(cfg.world.step_height_ratio, cfg.world.step_x)
    for f, v in terrain.model_fields(w, own).items():
        np.testing.assert_array_equal(v, getattr(m, f), err_msg=f)
    # the controller's map of the ground is the compiled ground
    for x in np.linspace(0.4, 2.0, 33):
        assert terrain.ground_height(w, None, x, 0.5) == pytest.approx(_ray_height(w, x), abs=1e-9)


def test_stairs_rise_a_quarter_of_leg_b_each():
    w = world_mod.load(_cfg(STAIRS).world)
    rise = w.leg_b_length / 4
    assert [_ray_height(w, x) for x in (0.55, 0.75, 1.05, 1.4)] == pytest.approx(
        [0, rise, 2 * rise, 3 * rise]
    )
    assert w.step_height == pytest.approx(3 * rise)


def test_the_slope_rises_at_its_angle_then_the_step():
    cfg = _cfg(SLOPE)
    w = world_mod.load(cfg.world)
    tan = math.tan(math.radians(cfg.world.slope_deg))
    for x in (0.6, 0.75, 0.95):
        assert _ray_height(w, x) == pytest.approx((x - 0.5) * tan, abs=1e-9)
    assert w.step_height == pytest.approx(0.5 * tan + w.leg_b_length / 4)


@pytest.mark.parametrize(
    "updates,msg",
    [
        ({"world.terrain": "stairs"}, "beyond the top stair's face"),  # the goal inside the last stair
        ({"world.goal_x": 0.5}, "beyond the step"),
        ({"world.terrain": "slope"}, "where the slope begins"),
        ({**SLOPE, "world.slope_deg": 60.0}, "at most 45"),
        ({"world.terrain": "hill"}, "choose one of step, stairs, slope"),
        ({**STAIRS, "world.stairs": 0}, "at least one stair"),
        ({"rollout.random_terrain": True, "rollout.step_x_noise": 0.4}, "makes no world"),
        ({"rollout.random_terrain": True, "rollout.height_min": 0.0}, "0 < height_min"),
        ({"ann.inputs": "pitch,sonar"}, "unknown input 'sonar'"),
        ({"world.servo_force": -1.0}, "servo_force=-1.0: give a torque limit"),
    ],
)
def test_impossible_terrain_is_a_clear_error(updates, msg):
    with pytest.raises(ConfigError, match=msg):
        config.validate(_cfg(updates))


def test_the_servos_torque_limit_is_the_mjcfs_unless_set():
    assert (world_mod.load(world_mod.WorldConfig()).model.actuator_forcerange == [-5.0, 5.0]).all()
    strong = world_mod.load(world_mod.WorldConfig(servo_force=10.0)).model
    assert (strong.actuator_forcerange == [-10.0, 10.0]).all() and strong.actuator_forcelimited.all()


def test_a_step_above_the_hips_is_built_with_a_warning():
    with pytest.warns(UserWarning, match="cannot reach"):
        w = world_mod.load(world_mod.WorldConfig(step_height_ratio=1.2))
    assert w.step_height == pytest.approx(1.2 * w.leg_b_length)
    with pytest.warns(UserWarning, match=r"height_max=1.0.*cannot reach"):
        config.validate(_cfg({"rollout.random_terrain": True, "rollout.height_max": 1.0}))


def test_the_papers_world_draws_no_terrain_and_drawing_keeps_the_starts():
    base = _cfg()
    w = world_mod.load(base.world)
    plain = rollout.sample_starts(w, base, jax.random.key(3), 5)
    drawn = rollout.sample_starts(w, _cfg({"rollout.random_terrain": True}), jax.random.key(3), 5)
    assert plain.terrain is None
    for a, b in zip(
        jax.tree.leaves((plain.qpos, plain.cpg)), jax.tree.leaves((drawn.qpos, drawn.cpg)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    r, x = np.asarray(drawn.terrain.ratio), np.asarray(drawn.terrain.face_x)
    assert ((0.1 <= r) & (r <= 0.45)).all() and (np.abs(x - 0.6) <= 0.15 + 1e-6).all()
    assert len(set(r.tolist())) == 5


def test_terrain_keys_never_meet_training_keys():
    keys = rollout.run_keys(0)
    named = {"init": keys.init, "train": keys.train, "heldout": keys.heldout, "validation": keys.validation}
    named["confirmation"] = jax.random.fold_in(keys.validation, 1)
    for g in range(200):
        named.update(
            zip((f"ask{g}", f"starts{g}", f"tell{g}"), rollout.generation_keys(keys, g), strict=True)
        )
    start_sets = [
        n for n in named if n.startswith("starts") or n in ("heldout", "validation", "confirmation")
    ]
    for n in start_sets:
        named[f"terrain of {n}"] = jax.random.fold_in(named[n], rollout.TERRAIN_KEY)
    data = {tuple(np.asarray(jax.random.key_data(k)).tolist()) for k in named.values()}
    assert len(data) == len(named)
    cfg = _cfg({"rollout.random_terrain": True})
    w = world_mod.load(cfg.world)
    held = rollout.run_starts(w, cfg, 0, "heldout").terrain
    train = [rollout.run_starts(w, cfg, 0, "training", g).terrain for g in range(50)]
    seen = {float(v) for t in train for v in np.asarray(t.ratio)}
    assert not seen & {float(v) for v in np.asarray(held.ratio)}


def _walker(cfg, n=1, scale=0.05):
    """Genomes around the prior (a creature that walks from the start), (n, n_genes)."""
    noise = np.asarray(jax.random.normal(jax.random.key(11), (n, cfg.ann.n_genes)), np.float32)
    return np.asarray(ann.prior_mean(cfg.ann), np.float32) + scale * noise


def _alone(cfg, ratio, face_x):
    """The config of one drawn terrain as the world's own."""
    world = dataclasses.replace(cfg.world, step_height_ratio=float(ratio), step_x=float(face_x))
    return dataclasses.replace(
        cfg, world=world, rollout=dataclasses.replace(cfg.rollout, random_terrain=False)
    )


@pytest.mark.parametrize("kind,updates", [KINDS[0], KINDS[1]])
def test_drawn_terrains_run_natively_as_each_terrain_alone(kind, updates):
    cfg = _cfg(
        updates,
        **{
            "rollout.random_terrain": True,
            "rollout.episode_seconds": 4.0,
            "ann.inputs": "contacts,ground_ahead",
        },
    )
    w = world_mod.load(cfg.world)
    starts = jax.tree.map(np.asarray, rollout.sample_starts(w, cfg, jax.random.key(5), 3))
    genomes = _walker(cfg, 2)
    together = engines.make(w, cfg, 2, 3, name="native", nthread=1).run(genomes, starts).summary
    for k in range(3):
        one = _alone(cfg, starts.terrain.ratio[k], starts.terrain.face_x[k])
        start = rollout.Start(starts.qpos[k : k + 1], jax.tree.map(lambda a: a[k : k + 1], starts.cpg))  # noqa: B023
        alone = engines.make(world_mod.load(one.world), one, 2, 1, name="native", nthread=1).run(
            genomes, start
        )
        for f, a, b in zip(rules.Summary._fields, together, alone.summary, strict=True):
            # the same episode: its terrain's fields are that world's, bit for bit, and the
            # rules read the drawn face and top as that world's constants; to the last ulp of
            # a float32 figure, as their float64 constants are summed in another order
            np.testing.assert_allclose(
                np.asarray(a)[:, k], np.asarray(b)[:, 0], rtol=1e-5, atol=1e-5, err_msg=f
            )
    assert np.ptp(together.final_distance) > 0.01  # the episodes went different ways


def test_a_batch_gets_the_worlds_terrain_back():
    cfg = _cfg({"rollout.random_terrain": True, "rollout.episode_seconds": 2.0})
    w = world_mod.load(cfg.world)
    drawn = jax.tree.map(np.asarray, rollout.sample_starts(w, cfg, jax.random.key(5), 2))
    plain = rollout.Start(drawn.qpos, drawn.cpg)
    genomes = _walker(cfg, 2)
    engine = engines.make(w, cfg, 2, 2, name="native", nthread=1)
    engine.run(genomes, drawn)
    again = engine.run(genomes, plain).summary
    fresh = engines.make(w, cfg, 2, 2, name="native", nthread=1).run(genomes, plain).summary
    for a, b in zip(again, fresh, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_drawn_terrain_in_mjx_is_that_terrain(tiny_run, tiny_mjx):
    """MJX computes a drawn terrain's fields in float32, within an ulp of its compiled
    world's, and an episode on the drawn terrain is the episode on that world, to float32's
    rounding; the terrain study's judge, end to end."""
    from quadstep._mjx import mjx
    from quadstep.runs.run import load
    from quadstep.studies import terrain as study

    run = load(tiny_run[0])
    for kind, updates in KINDS:
        w = world_mod.load(_cfg(updates).world)
        mx = mjx.put_model(w.model)
        for r, x in ((0.1, w.cfg.step_x), (0.45, w.cfg.step_x + 0.1)):
            params = terrain.TerrainParams(np.float32(r), np.float32(x))
            mine = terrain.apply(mx, w, params)
            theirs = mjx.put_model(world_mod.load(terrain.alone(w.cfg, params)).model)
            for f in terrain.FIELDS:
                np.testing.assert_allclose(
                    getattr(mine, f), getattr(theirs, f), rtol=2e-7, atol=1e-8, err_msg=f"{kind} {f}"
                )
    n = run.cfg.success.heldout_starts
    judge = study.Judge(run.cfg, len(study.HEIGHTS) * n)
    starts = study.drawn_starts(run, np.array(study.HEIGHTS))
    assert np.asarray(starts.terrain.ratio)[::n].tolist() == pytest.approx(list(study.HEIGHTS))
    got = judge.run(run.best_genome, starts)
    # the paper's step drawn (0.25 leg B at 0.6 m) against the tiny world, which is that step
    i = study.HEIGHTS.index(0.25)
    drawn = jax.tree.map(lambda a: a[i * n : (i + 1) * n], got["mjx"][0])
    own = tiny_mjx.evaluate(run.best_genome, study.drawn_starts(run, np.array([0.25]))._replace(terrain=None))
    np.testing.assert_allclose(drawn.final_distance, own.summary.final_distance, atol=1e-4)
    np.testing.assert_allclose(drawn.fitness, own.summary.fitness, rtol=1e-4)
    # and the engines as close as they are without drawn terrains (MJX float32, native float64)
    np.testing.assert_allclose(got["mjx"][0].final_distance, got["native"].final_distance, atol=0.06)
    rows = study.judge_run(judge, run)["heights"]
    assert [r["height"] for r in rows] == list(study.HEIGHTS)
    assert all(0 <= r["mjx"] <= 1 and 0 <= r["native"] <= 1 for r in rows)
    # a generalist's held-out terrains inside and outside its range share one batch: each
    # range's rates are those of its own starts run alone
    generalist = dataclasses.replace(run, cfg=run.cfg.replace({"rollout.random_terrain": True}))
    judged = study.judge_run(judge, generalist)
    r = generalist.cfg.rollout
    for name, (lo, hi) in (("inside", (r.height_min, r.height_max)), ("outside", study.OUTSIDE)):
        cfg = generalist.cfg.replace({"rollout.height_min": lo, "rollout.height_max": hi})
        held = rollout.run_starts(run.world, cfg, run.seed, "heldout")
        alone = judge.run(run.best_genome, study._padded(held, judge.n))
        assert judged[name]["range"][:2] == [lo, hi]
        assert judged[name]["mjx"] == success.episode_success(alone["mjx"][0])[:n].mean()
        assert judged[name]["native"] == success.episode_success(alone["native"])[:n].mean()


def test_optional_inputs_grow_the_network_and_read_the_ground():
    cfg = _cfg({"ann.inputs": "ground_ahead, pitch,contacts"})
    assert cfg.ann.extra_inputs == ("pitch", "contacts", "ground_ahead")
    assert cfg.ann.n_in == 13 and cfg.ann.n_genes == 13 * 16 + 16 + 16 * 16 + 16
    assert _cfg().ann.n_genes == 400 and controller.sense(None, _cfg().ann, None, None) is None
    w = world_mod.load(cfg.world)
    d = mujoco.MjData(w.model)
    for _ in range(100):  # settle standing at the start
        mujoco.mj_step(w.model, d)
    mujoco.mj_forward(w.model, d)
    obs = controller.observe(w, d.sensordata.astype(np.float32))
    feet = d.site_xpos[w.ids(mujoco.mjtObj.mjOBJ_SITE, C.FOOT_SITES)].astype(np.float32)
    pitch, *contacts, ahead = np.asarray(controller.sense(w, cfg.ann, obs, feet))
    assert abs(pitch) < 0.1 and contacts == [1.0] * 4 and ahead == 0.0
    # 0.3 m before the step's face, facing it: the ground ahead is the step, 1/4 of leg B up
    near = obs._replace(pos=np.array([0.45, 0.0, 0.2], np.float32))
    assert float(controller.sense(w, cfg.ann, near, feet + 2.0)[-1]) == pytest.approx(0.25)
    assert (np.asarray(controller.sense(w, cfg.ann, near, feet + 2.0))[1:5] == 0).all()  # feet in the air


def test_a_checkpoint_from_before_the_terrain_fields_is_of_todays_config():
    from quadstep.runs import checkpoint

    now = config.to_dict(_cfg())
    before = {sec: dict(fields) for sec, fields in now.items()}
    for sec, names in {
        "world": ("terrain", "stairs", "stair_run", "slope_deg", "slope_length"),
        "rollout": ("random_terrain", "height_min", "height_max", "step_x_noise"),
        "ann": ("inputs", "pitch_scale_deg", "ahead"),
    }.items():
        for n in names:
            del before[sec][n]
    assert config.diff(checkpoint._as_today(before), now) == []
    assert config.diff(before, now)  # as saved, the dicts differ


def test_the_study_finds_where_failures_fail_and_the_highest_climb():
    from quadstep.studies import terrain as study

    w = world_mod.load(_cfg().world)
    b, t = 3, 5  # episodes, steps
    foot = np.zeros((b, t, 4, 3), np.float32)
    foot[..., 0] = 0.5  # every foot before the face (0.6 m)
    foot[0, 2, 0, 2] = 0.08  # episode 0: FL rises to 8 cm
    foot[1, 3, 1, 2] = 0.04  # episode 1: FR to 4 cm
    foot[2, 1, 0, 2] = 0.09  # episode 2 succeeds: not counted
    ctrl = np.zeros((b, t, 12), np.float32)
    ctrl[0, :2, 4] = 0.3  # a servo 0.3 rad off its target: kp 20 x 0.3 = 6 N m > 5, at its limit
    pos = np.zeros((b, t, 3), np.float32)
    pos[0, :, 0] = [0.0, 0.1, 0.3, 0.2, 0.2]  # episode 0's torso got to 0.3 m, episode 1's to 0.5 m
    pos[1, 3, 0] = 0.5
    traj = rollout.Trajectory(**{f: np.zeros((b, t)) for f in rollout.Trajectory._fields})._replace(
        foot_pos=foot, active=np.ones((b, t), bool), ctrl=ctrl, qpos_joints=np.zeros((b, t, 12), np.float32),
        pos=pos,
    )  # fmt: skip
    on_step = np.full((b, 4), -1)
    on_step[1, :2] = 40  # episode 1: both front feet stood on the top, the hind feet never
    summary = rules.Summary(*[np.zeros(b, bool)] * len(rules.Summary._fields))._replace(
        fallen=np.array([True, False, False]), foot_on_step=on_step
    )
    got = study.limits(w, summary, traj, np.array([False, False, True]))
    assert got["front_foot_max_m"] == pytest.approx(0.06)  # the median of 8 and 4 cm
    assert got["servo_saturated"] == pytest.approx(2 / 10) and got["fallen"] == pytest.approx(0.5)
    assert got["torso_x_max_m"] == pytest.approx(0.4)  # the median of 0.3 and 0.5 m
    assert got["never_on_top"] == pytest.approx({"FL": 0.5, "FR": 0.5, "HL": 1.0, "HR": 1.0})
    assert study.limits(w, summary, traj, np.ones(b, bool))["front_foot_max_m"] is None
    rows = lambda ok: [{"height": h, "mjx": m, "native": m} for h, m in zip(study.HEIGHTS, ok, strict=False)]  # noqa: E731
    judged = {
        "h0.25/seed0": {"heights": rows([1, 1, 1, 0.9, 0.8, 0.5])},
        "h0.50/seed0": {"heights": rows([1, 1, 1, 1, 1, 1, 1, 0.85, 0.7])},
        "stairs3/seed0": {"heights": rows([1] * 11)},  # its heights are stairs' rises
    }
    assert study.highest_climb(judged) == ("h0.50/seed0", 0.45)


def test_runs_share_a_terrain_judge_only_where_it_compiles_the_same():
    """The study's judge is keyed on what it compiles: runs that differ in the step's height
    or face (every episode brings its own) share one; another servo, network input, goal or
    episode length gets its own."""
    from quadstep.studies import terrain as study

    base = study.judge_key(_cfg())
    assert study.judge_key(_cfg({"world.step_height_ratio": 0.5, "world.step_x": 0.8})) == base
    assert study.judge_key(_cfg({"rollout.random_terrain": True})) == base  # a generalist: drawn starts
    for other in (
        study.STRONG,
        {"ann.inputs": study.SENSING},
        STAIRS,
        {"rollout.episode_seconds": 10.0},
    ):
        assert study.judge_key(_cfg(other)) != base, other
    assert len({base, study.judge_key(_cfg(STAIRS))}) == 2  # hashable: a dict's key


def test_a_warm_case_starts_from_its_source_case_and_waits_for_it(tmp_path):
    """A warm-started case runs its source's world and network without the source's
    curriculum; named before its source has finished, it is refused and nothing is trained."""
    from quadstep.studies import terrain as study

    warm = study.case("h0.50_warm_servo15")
    cfg, src = study.case_config(warm), study.case_config(study.case(warm.init))
    assert cfg.world == src.world and cfg.ann == src.ann and not cfg.curriculum.key
    with pytest.raises(RunError, match=f"train case {warm.init} on seed 0 first"):
        study.train([warm], [0], tmp_path)
    assert not (tmp_path / warm.name).exists()
