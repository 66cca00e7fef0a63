"""Rerun recordings (`.rrd`, open with `rerun file.rrd`) of an episode.

Entities (timeline `step`, plus `time` in seconds):
  world/bin                      the bin's floor and walls (static boxes)
  world/objects/<name>           each object's mesh, posed every step (the target in orange)
  world/hand/taxels              every taxel as a point coloured by its reading (grey -> red)
  world/tactile_cloud            the accumulated tactile cloud
  world/ee_path                  the end-effector path so far
  world/voxels                   visited 1 cm voxels
  world/reconstruction           the final scored reconstruction, red (the paper's figures)
  world/ground_truth             the target's true surface at its true pose, green
  plots/<series>                 rewards, Chamfer (m), points, voxels visited
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from tactful_jax.sim.objects import load_object
from tactful_jax.sim.scene import BinSpec
from tactful_jax.viz.trace import EpisodeTrace

ENTITIES = ("world/bin", "world/hand/taxels", "world/tactile_cloud", "world/ee_path", "world/voxels",
            "world/reconstruction", "world/ground_truth")  # fmt: skip


def _taxel_colours(reading: np.ndarray) -> np.ndarray:
    r = np.clip(reading * 8.0, 0.0, 1.0)[:, None]  # 1/8 of full scale is already bright red
    grey, red = np.array([150, 150, 150]), np.array([255, 30, 30])
    return (grey + r * (red - grey)).astype(np.uint8)


def _bin_boxes(b: BinSpec):
    cx, cy = b.center_m
    hx, hy = b.inner_half_m
    h, t = b.wall_height_m, b.wall_thickness_m
    centres = [(cx, cy, -0.005), (cx + hx + t / 2, cy, h / 2), (cx - hx - t / 2, cy, h / 2),
               (cx, cy + hy + t / 2, h / 2), (cx, cy - hy - t / 2, h / 2)]  # fmt: skip
    halves = [(hx + t, hy + t, 0.005), (t / 2, hy + t, h / 2), (t / 2, hy + t, h / 2), (hx + t, t / 2, h / 2),
              (hx + t, t / 2, h / 2)]  # fmt: skip
    return np.array(centres), np.array(halves)


def write_recording(trace: EpisodeTrace, path, bin_spec: BinSpec, every: int = 1) -> Path:
    """Write the episode to `path` (.rrd); `every` logs one step in n."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("tactful_jax")
    rec.save(str(path))
    centres, halves = _bin_boxes(bin_spec)
    rec.log("world/bin", rr.Boxes3D(centers=centres, half_sizes=halves, colors=[120, 110, 100]), static=True)
    for i, name in enumerate(trace.objects):
        obj = load_object(name)
        colour = [255, 150, 40] if i == trace.target else [90, 140, 200]
        rec.log(f"world/objects/{name}", rr.Mesh3D(vertex_positions=obj.mesh_vertices, triangle_indices=obj.mesh_faces,
                                                   albedo_factor=colour), static=True)  # fmt: skip
    for t in range(0, trace.steps, every):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=t * trace.control_dt_s)
        for i, name in enumerate(trace.objects):
            q = trace.object_quat[t, i]
            xyzw = rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])
            rec.log(f"world/objects/{name}", rr.Transform3D(translation=trace.object_pos[t, i], quaternion=xyzw))
        rec.log("world/hand/taxels", rr.Points3D(trace.taxel_pos[t], colors=_taxel_colours(trace.taxel_reading[t]),
                                                 radii=0.002))  # fmt: skip
        rec.log("world/tactile_cloud", rr.Points3D(trace.cloud[t], colors=[230, 40, 200], radii=0.003))
        rec.log("world/ee_path", rr.LineStrips3D([trace.ee[: t + 1]], colors=[40, 200, 255]))
        v = trace.voxel_centres[t]
        rec.log("world/voxels", rr.Boxes3D(centers=v, half_sizes=np.full_like(v, 0.005), colors=[60, 200, 120, 60]))
        for k, series in trace.series.items():
            rec.log(f"plots/{k}", rr.Scalars(float(series[t])))
    rec.set_time("step", sequence=trace.steps - 1)
    rec.log("world/reconstruction", rr.Points3D(trace.reconstruction, colors=[230, 30, 30], radii=0.003))
    rec.log("world/ground_truth", rr.Points3D(trace.ground_truth, colors=[30, 200, 60], radii=0.002))
    rec.flush()
    del rec
    return path


def read_entities(path) -> dict[str, int]:
    """{entity path: rows} of a recording (to check what was written)."""
    from rerun.chunk import RrdReader

    out = {}
    for line in RrdReader(str(path)).store().summary().splitlines():
        parts = line.split()
        if parts and parts[0].startswith("/") and parts[1].startswith("rows="):
            out[parts[0].lstrip("/")] = int(parts[1].split("=")[1])
    return out
