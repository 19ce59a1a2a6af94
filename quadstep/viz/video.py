"""Videos of episodes: offscreen MuJoCo rendering, written as MP4 or GIF.

``episode_video(world, qpos, path, ...)`` renders an episode from its per-step
``qpos`` (T, nq) (``rollout.Trajectory.qpos``, or native MuJoCo's ``data.qpos``)
and writes ``path``: H.264 MP4 (imageio-ffmpeg) or, for ``.gif``, an animated
GIF (pillow) at a smaller size and frame rate, for READMEs.

The default camera follows the torso: it looks at a point a little ahead of
the torso on the way to the goal (smoothed over half a second, so the gait's
bob does not shake the picture), from behind and to the side, high enough to
see the step's riser, its top, and the goal.  The goal is marked by a flag
(drawn into the scene only; the model is not changed) and each frame carries a
caption: time, distance to the goal, and how the episode ended once it has.

Rendering needs an OpenGL context.  On Linux without a display, MuJoCo must be
imported with ``MUJOCO_GL=egl`` (Mesa renders on the CPU); ``import quadstep``
sets that default when neither MUJOCO_GL nor DISPLAY is set.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import imageio.v2 as imageio
import imageio.v3 as iio
import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

import quadstep
from quadstep import atomic
from quadstep.errors import VideoError

if TYPE_CHECKING:
    from quadstep.model.world import World


@dataclass(frozen=True)
class VideoConfig:
    """How episodes are filmed.

    Attributes:
      width, height: MP4 frame size (px), even, at most the MJCF's
        offwidth x offheight (1280 x 720).
      fps: MP4 frames per second; physics steps are subsampled (every
        round(1 / (fps * timestep))-th step is a frame), so the actual rate is
        1 / (stride * timestep), e.g. 25 fps at a 10 ms timestep.
      camera: "follow" (a free camera following the torso, below), or the name
        of an MJCF camera ("track": fixed offset from the torso; "top").
      distance: follow camera's distance from the point it looks at (m).
      azimuth, elevation: its direction (deg, MuJoCo's convention: azimuth 90
        looks along +y, elevation < 0 looks down).
      lead: the follow camera looks this fraction of the way from the torso
        to the goal (0: at the torso), so the goal stays in the picture.
      smooth_seconds: the follow camera's moving-average window (s).
      tail_seconds: the video runs on this long after the episode ended
        (goal reached, fall, or physics stopped) (s).
      gif_scale: GIF frame size as a fraction of width x height.
      gif_fps: GIF frames per second (GIFs get large: fewer frames).
      captions: draw time, distance to the goal and the outcome on each frame.
    """

    width: int = 640
    height: int = 360
    fps: int = 25
    camera: str = "follow"
    distance: float = 2.2
    azimuth: float = 62.0
    elevation: float = -24.0
    lead: float = 0.35
    smooth_seconds: float = 0.5
    tail_seconds: float = 1.0
    gif_scale: float = 0.625
    gif_fps: float = 12.5
    captions: bool = True

    def check(self, model: mujoco.MjModel | None = None) -> None:
        """Raise ValueError for a config no video can be made with."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"video.{f.name}={value} must be a finite number")
        if self.width < 16 or self.height < 16 or self.width % 2 or self.height % 2:
            raise ValueError(
                f"video.width={self.width} x video.height={self.height}: both must be even and >= 16 px"
            )
        if model is not None:
            vw, vh = model.vis.global_.offwidth, model.vis.global_.offheight
            if self.width > vw or self.height > vh:
                raise ValueError(
                    f"video {self.width}x{self.height} is larger than the MJCF's offscreen buffer "
                    f"{vw}x{vh}; lower video.width/height or raise <global offwidth offheight>"
                )
            if (
                self.camera != "follow"
                and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera) < 0
            ):
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(
                    f"video.camera={self.camera!r} is not 'follow' or a camera of the MJCF ({', '.join(names)})"
                )
        if not (self.fps > 0 and self.gif_fps > 0 and 0 < self.gif_scale <= 1):
            raise ValueError("video.fps and video.gif_fps must be > 0 and video.gif_scale in (0, 1]")
        if not (self.distance > 0 and self.smooth_seconds >= 0 and self.tail_seconds >= 0):
            raise ValueError("video.distance must be > 0, video.smooth_seconds and tail_seconds >= 0")


def stride(fps: float, timestep: float) -> int:
    """Physics steps per frame for a wanted frame rate (at least 1)."""
    return max(1, round(1.0 / (fps * timestep)))


def episode_frames(active: np.ndarray | None, n_steps: int, timestep: float, tail_seconds: float) -> int:
    """Steps worth filming: to the end of the episode (last active step) plus a tail."""
    if active is None or not np.asarray(active).any():
        return n_steps
    last = int(np.nonzero(np.asarray(active))[0][-1]) + 1
    return min(n_steps, last + round(tail_seconds / timestep))


def follow_targets(world: World, qpos: np.ndarray, cfg: VideoConfig, timestep: float) -> np.ndarray:
    """Where the follow camera looks at each step, (T, 3) (m).

    A point ``lead`` of the way from the torso to the goal (horizontally), at
    half the step's height above the torso's mean height, averaged over
    ``smooth_seconds`` (edges padded with the first/last value).
    """
    torso = np.asarray(qpos)[:, :3].astype(np.float64)
    goal = np.asarray(world.goal, np.float64)
    target = torso.copy()
    target[:, :2] += cfg.lead * (goal[:2] - torso[:, :2])
    target[:, 2] = 0.5 * (torso[:, 2] + world.step_height)
    w = max(1, round(cfg.smooth_seconds / timestep))
    if w > 1 and len(target) > 1:
        pad = np.concatenate(
            [np.repeat(target[:1], w // 2, 0), target, np.repeat(target[-1:], w - 1 - w // 2, 0)]
        )
        kernel = np.ones(w) / w
        target = np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(3)], axis=1)
    return target


def _add_geom(scene, gtype, size, pos, mat, rgba) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(
        g,
        gtype,
        np.asarray(size, np.float64),
        np.asarray(pos, np.float64),
        np.asarray(mat, np.float64).reshape(9),
        np.asarray(rgba, np.float32),
    )
    g.category = mujoco.mjtCatBit.mjCAT_DECOR
    g.segid = -1  # not a model object (segmentation shows it as background)
    scene.ngeom += 1


def _add_flag(scene, world) -> None:
    """A pole and a pennant standing on the goal (scene decoration only)."""
    gx, gy, gz = world.goal
    h = 0.35
    _add_geom(
        scene,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        [0.006, h / 2, 0],
        [gx, gy, gz + h / 2],
        np.eye(3),
        [0.2, 0.2, 0.2, 1],
    )
    _add_geom(
        scene,
        mujoco.mjtGeom.mjGEOM_BOX,
        [0.001, 0.06, 0.035],
        [gx, gy + 0.06, gz + h - 0.035],
        np.eye(3),
        [0.85, 0.1, 0.1, 1],
    )


def _font(size: int):

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pillow without FreeType: the small bitmap font
        return ImageFont.load_default()


def _caption(img: np.ndarray, text: str, font) -> np.ndarray:

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    _, _, w, h = d.textbbox((0, 0), text, font=font)
    pad = max(3, h // 4)
    d.rectangle([0, 0, w + 2 * pad, h + 2 * pad], fill=(255, 255, 255))
    d.text((pad, pad), text, fill=(20, 20, 20), font=font)
    return np.asarray(im)


def captions_for(world: World, qpos: np.ndarray, timestep: float, summary: Any = None) -> list[str]:
    """One caption per step: time, torso-goal distance, and the outcome once known.

    ``summary``: a per-episode ``rules.Summary`` (numpy scalars), or None.
    """
    pos = np.asarray(qpos)[:, :2]
    dist = np.linalg.norm(pos - np.asarray(world.goal[:2]), axis=1)
    t = np.arange(len(pos)) * timestep
    out = [f"t {t[i]:5.2f} s   goal {dist[i]:4.2f} m" for i in range(len(pos))]
    if summary is None:
        return out
    goal_step = int(summary.steps_to_goal)
    cross_step = int(summary.steps_to_cross)
    for i in range(len(out)):
        notes = []
        if 0 <= cross_step <= i:
            notes.append(f"on the step at {cross_step * timestep:.1f} s")
        if 0 <= goal_step <= i:
            notes.append(f"goal reached at {goal_step * timestep:.1f} s")
        if notes:
            out[i] += "   " + ", ".join(notes)
    return out


def _check_mujoco_gl() -> None:
    """VideoError if MUJOCO_GL was a value MuJoCo refuses (``quadstep`` took it out of the
    environment so that mujoco could be imported; see quadstep/__init__.py)."""
    if quadstep._bad_mujoco_gl is not None:
        bad = quadstep._bad_mujoco_gl
        why = (
            "asks for OSMesa, which is not installed"
            if bad.lower().strip() == "osmesa"
            else "is not an OpenGL backend MuJoCo knows"
        )
        raise VideoError(
            f"MUJOCO_GL={bad!r} {why}, so nothing can be rendered; set MUJOCO_GL=egl (offscreen, "
            "no display needed), osmesa (software; needs libOSMesa) or glfw (needs a display), "
            "or leave it unset"
        )


def render(
    world: World,
    qpos: np.ndarray,
    *,
    cfg: VideoConfig | None = None,
    timestep: float | None = None,
    every: int = 1,
    captions: Sequence[str] | None = None,
    size: tuple[int, int] | None = None,
    segmentation: bool = False,
) -> Iterator[np.ndarray]:
    """Yield RGB frames (H, W, 3) uint8 of every ``every``-th row of qpos (T, nq).

    ``size`` (width, height) overrides cfg's; ``captions`` (T,) strings are drawn
    on the frames they belong to.  With ``segmentation`` the frames are instead
    (H, W, 2) int32: the id and ``mjtObj`` type of the object seen at each pixel
    (-1 for none), e.g. to check what the camera shows.
    """
    cfg = cfg or VideoConfig()
    timestep = timestep or float(world.model.opt.timestep)
    width, height = size or (cfg.width, cfg.height)
    model = world.model
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos has shape {qpos.shape}; expected (T, nq={model.nq}) for one episode")
    dataclasses.replace(cfg, width=width, height=height).check(model)
    _check_mujoco_gl()
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as e:  # no OpenGL context: the usual cause is a missing MUJOCO_GL
        raise VideoError(
            f"cannot open an offscreen OpenGL context ({e}); on a machine without a display run with "
            "MUJOCO_GL=egl (set before mujoco is imported; Mesa's EGL renders on the CPU)"
        ) from None
    data = mujoco.MjData(model)
    if cfg.camera == "follow":
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.distance, camera.azimuth, camera.elevation = cfg.distance, cfg.azimuth, cfg.elevation
        targets = follow_targets(world, qpos, cfg, timestep)
    else:
        camera = cfg.camera
        targets = None
    if segmentation:
        renderer.enable_segmentation_rendering()
        captions = None
    font = _font(max(10, height // 24)) if captions is not None else None
    try:
        for t in range(0, len(qpos), every):
            data.qpos[:] = qpos[t]
            mujoco.mj_forward(model, data)
            if targets is not None:
                camera.lookat[:] = targets[t]
            renderer.update_scene(data, camera)
            _add_flag(renderer.scene, world)
            img = renderer.render()
            if captions is not None:
                img = _caption(img, captions[t], font)
            yield img
    finally:
        renderer.close()


def write(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> Path:
    """Encode frames (H, W, 3) uint8: ``.mp4`` as H.264 (yuv420p, plays everywhere), ``.gif``
    looping, with one adaptive palette per frame.  Returns the path.

    Atomic: the video is encoded into a temporary file beside ``path`` and renamed over it once
    complete, so an interrupted render never leaves a truncated video that would later pass for
    the real one.
    """
    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{path}: write .mp4 or .gif")

    tmp = atomic.temporary(path, keep_suffix=True)  # ffmpeg picks the container by the suffix
    try:
        _encode(tmp, frames, fps)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _encode(path: Path, frames: Iterable[np.ndarray], fps: float) -> Path:
    suffix = path.suffix.lower()
    if suffix == ".gif":
        images = [Image.fromarray(f).quantize(colors=128, dither=Image.Dither.NONE) for f in frames]
        if not images:
            raise ValueError("no frames to write")
        images[0].save(
            path,
            save_all=True,
            append_images=images[1:],
            duration=round(1000.0 / fps),
            loop=0,
            optimize=True,
        )
        return path
    if suffix != ".mp4":
        raise ValueError(f"{path}: write .mp4 or .gif")

    writer = imageio.get_writer(
        os.fspath(path),
        fps=fps,
        codec="libx264",
        quality=7,
        pixelformat="yuv420p",
        macro_block_size=2,
        ffmpeg_log_level="error",
    )
    n = 0
    with _ffmpeg_quietly():
        try:
            for f in frames:
                writer.append_data(f)
                n += 1
        finally:
            writer.close()
    if n == 0:
        path.unlink(missing_ok=True)
        raise ValueError("no frames to write")
    return path


@contextlib.contextmanager
def _ffmpeg_quietly():
    """imageio-ffmpeg starts ffmpeg with subprocess (fork and exec at once, in C), which Python
    warns about once JAX's threads run; nothing runs between that fork and the exec."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        yield


def episode_video(
    world: World,
    qpos: np.ndarray,
    path: str | Path,
    *,
    cfg: VideoConfig | None = None,
    timestep: float | None = None,
    active: np.ndarray | None = None,
    summary: Any = None,
) -> Path:
    """Film one episode and write it to ``path`` (.mp4 or .gif).

    Args:
      qpos: (T, nq) positions per step (``Trajectory.qpos[i]``).
      timestep: seconds per step (default: the model's).
      active: (T,) the steps while the episode ran; the video stops
        ``tail_seconds`` after the last (None: film every step).
      summary: the episode's ``rules.Summary`` (numpy scalars), for captions.
    """
    cfg = cfg or VideoConfig()
    timestep = timestep or float(world.model.opt.timestep)
    path = Path(path)
    n = episode_frames(active, len(qpos), timestep, cfg.tail_seconds)
    qpos = np.asarray(qpos)[:n]
    caps = captions_for(world, qpos, timestep, summary) if cfg.captions else None
    if path.suffix.lower() == ".gif":
        every = stride(cfg.gif_fps, timestep)
        size = (_even(cfg.width * cfg.gif_scale), _even(cfg.height * cfg.gif_scale))
    else:
        every = stride(cfg.fps, timestep)
        size = (cfg.width, cfg.height)
    frames = render(world, qpos, cfg=cfg, timestep=timestep, every=every, captions=caps, size=size)
    return write(path, frames, 1.0 / (every * timestep))


def _even(x: float) -> int:
    return max(16, int(round(x / 2)) * 2)


def read_frames(path: str | Path) -> np.ndarray:
    """Decode a video written by ``write`` into (n, H, W, 3) uint8 (for checks and notebooks)."""
    path = Path(path)
    if path.suffix.lower() == ".gif":
        return np.stack([f[..., :3] for f in iio.imiter(path)])
    with _ffmpeg_quietly():
        return np.stack(list(iio.imiter(path, plugin="FFMPEG")))


__all__ = [
    "VideoConfig",
    "VideoError",
    "episode_video",
    "render",
    "write",
    "read_frames",
    "follow_targets",
    "captions_for",
    "stride",
]
