"""The MJCF matches the paper's body and the world's rules."""

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from quadstep import constants as C
from quadstep.model import world


@pytest.fixture(scope="module")
def w():
    return world.load()


def _joint(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)


def test_three_hinges_per_leg_with_the_papers_axes_and_ranges(w):
    m = w.model
    for leg in C.LEGS:
        j1, j2, j3 = (_joint(m, f"{leg}_{j}") for j in C.JOINTS_PER_LEG)
        for j in (j1, j2, j3):
            assert j >= 0 and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        np.testing.assert_allclose(np.abs(m.jnt_axis[j1]), [0, 0, 1])  # vertical: swing
        np.testing.assert_allclose(np.abs(m.jnt_axis[j2]), [1, 0, 0])  # axis of travel: lift
        np.testing.assert_allclose(np.abs(m.jnt_axis[j3]), [1, 0, 0])
        np.testing.assert_allclose(m.jnt_range[j1], np.radians([-50, 50]))
        np.testing.assert_allclose(m.jnt_range[j2], np.radians([-60, 60]))
        np.testing.assert_allclose(m.jnt_range[j3], np.radians([-60, 60]))
        # joints 1 and 2 at the same place (torso -> leg A), joint 3 at leg A's end
        assert m.jnt_bodyid[j1] == m.jnt_bodyid[j2] != m.jnt_bodyid[j3]
        np.testing.assert_allclose(m.jnt_pos[j1], m.jnt_pos[j2])


def test_leg_a_sideways_leg_b_down(w):
    m = w.model
    for leg in C.LEGS:
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_legB")
        offset = m.body_pos[b]  # leg B's origin in leg A's frame = leg A's end
        assert abs(offset[1]) > 0.1 and abs(offset[0]) < 1e-9 and abs(offset[2]) < 1e-9
        foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{leg}_foot")
        assert m.site_pos[foot][2] < -0.1 and abs(m.site_pos[foot][1]) < 1e-9


def test_one_position_servo_per_joint_in_joint_range(w):
    m = w.model
    assert m.nu == 12
    for i, name in enumerate(C.JOINT_NAMES):
        assert m.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert m.actuator_trnid[i, 0] == _joint(m, name)
        assert m.actuator_gainprm[i, 0] > 0 and m.actuator_biasprm[i, 1] == -m.actuator_gainprm[i, 0]
        np.testing.assert_allclose(m.actuator_ctrlrange[i], m.jnt_range[_joint(m, name)])


def test_step_height_is_a_quarter_of_leg_b(w):
    m = w.model
    assert w.leg_b_length == pytest.approx(0.2)
    step = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, C.STEP_GEOM)
    top = m.geom_pos[step][2] + m.geom_size[step][2]
    assert top == pytest.approx(w.leg_b_length / 4)
    assert w.step_height == pytest.approx(top)
    # in front of the start, the goal beyond it, on top of the step
    assert 0 < w.cfg.step_x == pytest.approx(m.geom_pos[step][0] - m.geom_size[step][0])
    assert w.goal[0] > w.cfg.step_x and w.goal[2] == pytest.approx(top)


def test_step_height_follows_leg_b_when_the_leg_changes(tmp_path):
    src = C.ASSETS_DIR
    (tmp_path / "quadruped.xml").write_text(
        (src / "quadruped.xml").read_text().replace('0 0 -0.2"', '0 0 -0.24"')
    )
    (tmp_path / "scene.xml").write_text((src / "scene.xml").read_text())
    w2 = world.load(world.WorldConfig(mjcf=str(tmp_path / "scene.xml")))
    assert w2.leg_b_length == pytest.approx(0.24)
    assert w2.step_height == pytest.approx(0.06)


def test_other_step_ratios():
    assert world.load(world.WorldConfig(step_height_ratio=0.5)).step_height == pytest.approx(0.1)


def test_only_feet_collide_and_only_with_floor_and_step(w):
    m = w.model
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    feet = set(w.foot_geoms)
    others = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in (C.FLOOR_GEOM, C.STEP_GEOM)}
    pairs = {tuple(sorted(p)) for p in zip(m.pair_geom1, m.pair_geom2, strict=False)}
    assert pairs == {tuple(sorted((f, o))) for f in feet for o in others}


def test_sensors_for_goal_step_and_tilt(w):
    for s in (C.SENSOR_GOAL, C.SENSOR_STEP, C.SENSOR_UP, *C.J1_NAMES):
        assert s in w.sensor
    d = mujoco.MjData(w.model)
    mujoco.mj_forward(w.model, d)
    np.testing.assert_allclose(
        d.sensordata[w.sensor[C.SENSOR_GOAL]][:2], w.goal[:2] - w.start_pos[:2], atol=1e-9
    )
    assert d.sensordata[w.sensor[C.SENSOR_UP]][2] == pytest.approx(1.0)


def test_standing_still_is_stable_in_native_mujoco(w):
    m = w.model
    d = mujoco.MjData(m)
    for _ in range(300):
        mujoco.mj_step(m, d)
    assert 0.17 < d.qpos[2] < 0.23
    assert d.sensordata[w.sensor[C.SENSOR_UP]][2] > math.cos(math.radians(5))


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"step_height_ratio": 0.0}, "step_height_ratio"),
        ({"step_height_ratio": -0.25}, "step_height_ratio"),
        ({"goal_x": 0.5}, "beyond the step"),
        ({"mjcf": "/nonexistent/scene.xml"}, "does not exist"),
    ],
)
def test_bad_world_config_is_a_clear_error(kw, msg):
    with pytest.raises(world.WorldError, match=msg):
        world.load(world.WorldConfig(**kw))


def test_unparsable_mjcf_names_file_and_line(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco>\n  <worldbody>\n    <geom type='box' size='1'\n</mujoco>\n")
    with pytest.raises(world.WorldError, match="does not parse") as e:
        world.load(world.WorldConfig(mjcf=str(bad)))
    assert str(bad) in str(e.value)


def test_assets_path_exists():
    assert Path(C.SCENE_XML).is_file()
