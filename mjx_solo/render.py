"""Render qpos trajectories to video with MuJoCo's offscreen renderer.

Needs an OpenGL backend: MUJOCO_GL=egl (GPU, or Mesa's software EGL on CPU) or
MUJOCO_GL=osmesa. can_render() says whether one works here, so callers can skip
videos gracefully on machines without one.
"""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np


@functools.lru_cache(maxsize=1)
def can_render() -> bool:
    try:
        r = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 32, 32)
        r.close()
        return True
    except Exception:  # noqa: BLE001 - any GL failure means "cannot render"
        return False


def render_frames(model: mujoco.MjModel, qpos: np.ndarray, every: int = 20,
                  width: int = 480, height: int = 360, distance: float = 1.0) -> list:
    """Frames (H, W, 3) of qpos (T, nq), one per `every` steps, camera tracking the base."""
    data = mujoco.MjData(model)
    cam = mujoco.MjvCamera()
    cam.distance, cam.elevation, cam.azimuth = distance, -20.0, 120.0
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = [1, 1, 1, 0, 0, 0]  # visuals; hide collision primitives (group 3)
    frames = []
    with mujoco.Renderer(model, height, width) as r:
        for q in qpos[::every]:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            cam.lookat[:] = [q[0], q[1], 0.15]
            r.update_scene(data, camera=cam, scene_option=opt)
            frames.append(r.render().copy())
    return frames


def write_video(path: Path, frames: list, fps: int) -> Path | None:
    """Write an mp4 (needs ffmpeg) or, failing that, a gif; returns the path written."""
    import shutil

    import mediapy

    if shutil.which("ffmpeg") is None:
        try:  # the ffmpeg binary shipped by the imageio-ffmpeg wheel
            import imageio_ffmpeg

            mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
        except (ImportError, RuntimeError):
            pass
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mediapy.write_video(path, frames, fps=fps)
        return path
    except Exception:  # noqa: BLE001 - no ffmpeg: fall back to a gif via Pillow
        from PIL import Image

        gif = path.with_suffix(".gif")
        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(gif, save_all=True, append_images=imgs[1:], duration=int(1000 / fps),
                     loop=0)
        return gif
