"""Videos: offscreen rendering (MUJOCO_GL=egl, set in conftest), the follow camera, MP4 and GIF."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from quadstep import config
from quadstep.viz import video

ROOT = Path(__file__).resolve().parent.parent
SMALL = video.VideoConfig(width=160, height=96, gif_scale=0.5, tail_seconds=0.2)


@pytest.fixture(scope="module")
def passive_episode(tiny_world):
    """1 s of real native physics: the creature released at its start pose with the servos
    holding zero, settling under gravity.  qpos (100, nq)."""
    m = tiny_world.model
    d = mujoco.MjData(m)
    rows = []
    for _ in range(100):
        rows.append(d.qpos.copy())
        mujoco.mj_step(m, d)
    return np.array(rows)


def _sweep(world, n=240):
    """Poses carried from the start to the goal in 2.4 s (10 ms steps; the torso lifted onto
    the step past its face)."""
    q = np.tile(world.model.qpos0, (n, 1))
    q[:, 0] = np.linspace(0.0, world.cfg.goal_x, n)
    q[:, 2] += np.where(q[:, 0] > world.cfg.step_x, world.step_height, 0.0)
    return q


def _pixels(seg, world, objtype, name):
    oid = mujoco.mj_name2id(world.model, objtype, name)
    return (seg[..., 1] == objtype) & (seg[..., 0] == oid)


def test_follow_camera_keeps_torso_step_and_goal_in_view(tiny_world):
    w = tiny_world
    frames = list(video.render(w, _sweep(w), cfg=SMALL, every=20, segmentation=True))
    assert len(frames) == 12 and frames[0].shape == (96, 160, 2)
    for seg in frames:
        torso = _pixels(seg, w, mujoco.mjtObj.mjOBJ_GEOM, "torso")
        assert torso.sum() > 20, "the torso is out of the picture"
        ys, xs = np.nonzero(torso)
        # the camera follows: the torso stays in the middle of the frame, 1.6 m of travel or not
        assert 0.15 * 160 < xs.mean() < 0.85 * 160 and 0.15 * 96 < ys.mean() < 0.85 * 96
        assert _pixels(seg, w, mujoco.mjtObj.mjOBJ_GEOM, "step").sum() > 100
        assert _pixels(seg, w, mujoco.mjtObj.mjOBJ_SITE, "goal").sum() > 5
    # a fixed camera does not follow: the same sweep moves the torso across (or out of) the top view
    top = [
        _pixels(s, w, mujoco.mjtObj.mjOBJ_GEOM, "torso")
        for s in video.render(
            w, _sweep(w), cfg=dataclasses.replace(SMALL, camera="top"), every=20, segmentation=True
        )
    ]
    xs = [np.nonzero(t)[1].mean() for t in top if t.any()]
    assert max(xs) - min(xs) > 30


def test_the_body_reads_clearly_against_the_floor(tiny_world, passive_episode):
    w = tiny_world
    q = passive_episode[-1:]
    rgb = next(video.render(w, q, cfg=SMALL))
    seg = next(video.render(w, q, cfg=SMALL, segmentation=True))
    torso = _pixels(seg, w, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    floor = _pixels(seg, w, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert torso.sum() > 20 and floor.sum() > 1000
    body = rgb[torso].astype(float).mean(axis=0)
    ground = rgb[floor].astype(float).mean(axis=0)
    assert 40 < rgb.mean() < 230, "the frame is nearly black or washed out"
    assert body[2] > body[0] + 40, f"the torso should read blue, got RGB {body}"
    assert np.abs(body - ground).sum() > 80, "the torso does not stand out from the floor"


@pytest.mark.filterwarnings("ignore:os.fork")  # imageio's metadata read starts ffmpeg
def test_mp4_and_gif_hold_the_episode_at_their_frame_rates(tiny_world, passive_episode, tmp_path):
    w = tiny_world
    mp4 = video.episode_video(w, passive_episode, tmp_path / "e.mp4", cfg=SMALL, timestep=0.01)
    gif = video.episode_video(w, passive_episode, tmp_path / "e.gif", cfg=SMALL, timestep=0.01)
    a, b = video.read_frames(mp4), video.read_frames(gif)
    assert a.shape == (25, 96, 160, 3)  # 100 steps of 10 ms at 25 fps: every 4th step
    assert b.shape == (13, 48, 80, 3)  # at 12.5 fps and half the size: every 8th step
    import imageio.v3 as iio

    assert iio.immeta(mp4, plugin="FFMPEG")["fps"] == pytest.approx(25.0)
    direct = list(
        video.render(
            w, passive_episode, cfg=SMALL, every=4, captions=video.captions_for(w, passive_episode, 0.01)
        )
    )
    err = np.abs(a.astype(float) - np.array(direct, float)).mean()
    assert err < 8, f"the MP4 is not the rendered episode (mean abs error {err:.1f})"


def test_video_ends_a_tail_after_the_episode(tiny_world, passive_episode, tmp_path):
    active = np.arange(100) < 40  # the episode ended (say, at the goal) after 40 steps
    path = video.episode_video(
        tiny_world, passive_episode, tmp_path / "e.mp4", cfg=SMALL, timestep=0.01, active=active
    )
    # 40 steps + 0.2 s tail = 60 steps, a frame every 4
    assert len(video.read_frames(path)) == 15


def test_captions_only_touch_the_corner(tiny_world, passive_episode):
    q = passive_episode[:1]
    plain = next(video.render(tiny_world, q, cfg=SMALL))
    cap = next(video.render(tiny_world, q, cfg=SMALL, captions=["t 0.00 s   goal 1.60 m"]))
    assert np.abs(cap[:12, :60].astype(int) - plain[:12, :60]).sum() > 0
    assert np.array_equal(cap[48:], plain[48:])
    caps = video.captions_for(tiny_world, np.tile(q, (3, 1)), 0.5)
    # the passive body stays where it started: the distance to the goal is the course's
    assert caps[2].startswith(f"t  1.00 s   goal {tiny_world.start_distance:.2f} m")


@pytest.mark.parametrize(
    "change,msg",
    [
        ({"width": 161}, "must be even"),
        ({"camera": "nope"}, "top, track"),
        ({"width": 2560, "height": 1440}, "offscreen buffer"),
        ({"fps": 0}, "video.fps"),
    ],
)
def test_bad_video_settings_say_what_to_change(tiny_world, passive_episode, change, msg):
    cfg = dataclasses.replace(SMALL, **change)
    with pytest.raises(ValueError, match=msg):
        cfg.check(tiny_world.model)
    with pytest.raises(ValueError, match=msg):
        next(video.render(tiny_world, passive_episode, cfg=cfg))


def test_config_validate_checks_the_video_section():
    with pytest.raises(config.ConfigError, match="even"):
        config.validate(config.override(config.default_config(), ["video.height=99"]))


def test_without_an_opengl_context_the_error_says_to_use_egl():
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    env["MUJOCO_GL"] = "glfw"  # needs a display, which there is none of
    code = (
        "from quadstep.model import world\nfrom quadstep.viz import video\n"
        "w = world.load()\n"
        "try:\n"
        "    next(video.render(w, w.model.qpos0[None]))\n"
        "except video.VideoError as e:\n"
        "    print('VideoError:', e)\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert "VideoError:" in p.stdout and "MUJOCO_GL=egl" in p.stdout, p.stdout + p.stderr
