"""MP4 videos of an episode from a fixed camera with MuJoCo's renderer, offscreen and headless.

MuJoCo picks its OpenGL backend from `MUJOCO_GL` when it is first imported, and a backend that
cannot start can abort the process; so rendering runs in a child process
(`python -m tactful_jax.viz.video`) with `MUJOCO_GL` set to `egl` unless the caller set
another (`osmesa` also works headless), and a failure there is reported as an error here.
Frames are encoded with the ffmpeg that `imageio-ffmpeg` ships.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CAMERA = {"lookat": (0.70, 0.0, 0.08), "distance": 1.25, "azimuth": 150.0, "elevation": -35.0}
"""A fixed camera on the bin (arm base frame = world)."""


def render_video(trace, objects: tuple[str, ...], path, width: int = 480, height: int = 360, fps: float | None = None,
                 camera: dict | None = None, frame_png: str | None = None, timeout_s: float = 900) -> dict:  # fmt: skip
    """Render `trace` (an `EpisodeTrace`) to an MP4 at `path`; returns {frames, width, height, fps, path}.

    `frame_png`: also save the middle frame as a PNG (for READMEs)."""
    if width < 16 or height < 16 or width % 2 or height % 2:
        raise ValueError(f"video size must be even and >= 16 pixels, got {width} x {height}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fps = fps or 1.0 / trace.control_dt_s
    with tempfile.TemporaryDirectory() as tmp:
        states = Path(tmp) / "states.npz"
        np.savez(states, qpos=trace.qpos, mocap_pos=trace.mocap_pos, mocap_quat=trace.mocap_quat)
        job = {"objects": list(objects), "states": str(states), "out": str(path), "width": width, "height": height,
               "fps": fps, "camera": camera or CAMERA, "frame_png": frame_png}  # fmt: skip
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        if env["MUJOCO_GL"] in ("disable", "disabled", "off", "false", "0"):
            env["MUJOCO_GL"] = "egl"
        res = subprocess.run([sys.executable, "-m", "tactful_jax.viz.video", json.dumps(job)], env=env,
                             capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
    if res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-5:]
        raise RuntimeError(
            f"rendering failed (MUJOCO_GL={env['MUJOCO_GL']}; try MUJOCO_GL=osmesa): " + " | ".join(tail)
        )
    return json.loads(res.stdout.strip().splitlines()[-1])


def _render(job: dict) -> dict:
    import imageio.v2 as imageio
    import mujoco

    from tactful_jax.sim.scene import SceneConfig, build_spec

    spec, _ = build_spec(SceneConfig(objects=tuple(job["objects"])))
    model = spec.compile()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, job["width"])
    model.vis.global_.offheight = max(model.vis.global_.offheight, job["height"])
    data = mujoco.MjData(model)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = job["camera"]["lookat"]
    cam.distance, cam.azimuth, cam.elevation = (job["camera"][k] for k in ("distance", "azimuth", "elevation"))
    renderer = mujoco.Renderer(model, job["height"], job["width"])
    with np.load(job["states"]) as z:
        qpos, mpos, mquat = z["qpos"], z["mocap_pos"], z["mocap_quat"]
    writer = imageio.get_writer(job["out"], fps=job["fps"], codec="libx264", macro_block_size=1,
                                ffmpeg_log_level="error")  # fmt: skip
    for t in range(len(qpos)):
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = qpos[t], mpos[t], mquat[t]
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=cam)
        frame = renderer.render()
        writer.append_data(frame)
        if job["frame_png"] and t == len(qpos) // 2:
            imageio.imwrite(job["frame_png"], frame)
    writer.close()
    return {"frames": len(qpos), "width": job["width"], "height": job["height"], "fps": job["fps"], "path": job["out"]}


def read_video(path) -> tuple[int, tuple[int, int]]:
    """(frames, (width, height)) of an MP4, decoded with ffmpeg."""
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(path))
    n, size = 0, None
    for frame in reader:
        n, size = n + 1, (frame.shape[1], frame.shape[0])
    reader.close()
    return n, size


if __name__ == "__main__":
    print(json.dumps(_render(json.loads(sys.argv[1]))))
