"""One episode, stepped unbatched and kept as NumPy arrays for recordings, videos and plots."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tactful_jax import sim
from tactful_jax.envs.bin_search import TAXEL_OFFSET, BinSearchEnv
from tactful_jax.geometry.transforms import quat_rotate
from tactful_jax.sim import taxels as tx

SERIES = ("reward", "r_contact", "r_explore", "r_recon", "chamfer_m", "points", "voxels_visited")


@dataclasses.dataclass
class EpisodeTrace:
    """Per step t (T steps after the reset, index 0 is the reset state)."""

    objects: tuple[str, ...]
    target: int
    qpos: np.ndarray  # [T, nq] for rendering
    mocap_pos: np.ndarray  # [T, nmocap, 3]
    mocap_quat: np.ndarray  # [T, nmocap, 4]
    object_pos: np.ndarray  # [T, n_obj, 3]
    object_quat: np.ndarray  # [T, n_obj, 4]
    ee: np.ndarray  # [T, 3] end-effector centre
    taxel_pos: np.ndarray  # [T, 1062, 3]
    taxel_reading: np.ndarray  # [T, 1062] sensed / full scale (0..1)
    cloud: list[np.ndarray]  # T x [n_t, 3] accumulated tactile cloud
    voxel_centres: list[np.ndarray]  # T x [v_t, 3] visited voxels
    series: dict[str, np.ndarray]  # name -> [T]
    reconstruction: np.ndarray  # [M, 3] final scored reconstruction (completed when enabled)
    ground_truth: np.ndarray  # [G, 3] target surface at its final true pose
    outcome: dict[str, float]
    control_dt_s: float

    @property
    def steps(self) -> int:
        return len(self.qpos)


def collect_trace(env: BinSearchEnv, policy, policy_state, key: jax.Array, steps: int, progress=None) -> EpisodeTrace:
    """Run one episode (until done or `steps`) with `policy(state, obs_state, key) -> (action, state)`."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    act = jax.jit(policy)
    spec = env.voxel_spec
    shape = np.array(spec.shape)
    k_reset, k_run = jax.random.split(key)
    state = reset(k_reset)

    @jax.jit
    def snapshot(state):
        ts = state.pipeline_state
        d = ts.sim.data
        pos, _ = tx.taxel_frames(env.taxel_model, d)
        return dict(qpos=d.qpos, mocap_pos=d.mocap_pos, mocap_quat=d.mocap_quat,
                    object_pos=sim.object_positions(env.scene, ts.sim), object_quat=sim.object_quats(env.scene, ts.sim),
                    ee=sim.ee_center(env.scene, ts.sim), taxel_pos=pos,
                    taxel_reading=ts.history[-1, TAXEL_OFFSET : TAXEL_OFFSET + env.taxel_model.num_taxels],
                    points=ts.points.points, count=ts.points.count, visited=ts.voxels.visited)  # fmt: skip

    rows = []
    for i, k in enumerate(jax.random.split(k_run, steps + 1)):
        snap = jax.device_get(snapshot(state))
        snap["metrics"] = jax.device_get(state.metrics)
        rows.append(snap)
        if progress is not None:
            progress(i)
        if i == steps or float(state.done) > 0:
            break
        k_act, _ = jax.random.split(k)
        action, policy_state = act(policy_state, state.obs["state"], k_act)
        state = step(state, action)
    ts = state.pipeline_state
    recon, mask = jax.jit(env.reconstruction)(ts.points, jax.random.PRNGKey(0))
    t = int(ts.target)
    obj_pos, obj_quat = rows[-1]["object_pos"][t], rows[-1]["object_quat"][t]
    gt = np.asarray(quat_rotate(jnp.asarray(obj_quat)[None], jnp.asarray(env.gt_points[t])) + obj_pos)

    def centres(visited):
        ijk = np.stack(np.unravel_index(np.flatnonzero(visited), shape), -1)
        return (np.asarray(spec.lower_m) + (ijk + 0.5) * spec.resolution_m).astype(np.float32)

    stack = lambda name: np.stack([np.asarray(r[name]) for r in rows])  # noqa: E731
    m = rows[-1]["metrics"]
    outcome = {k: float(m[k]) for k in ("success", "failure_misidentified", "failure_safety", "timeout", "chamfer_m",
                                        "points", "steps") if k in m}  # fmt: skip
    return EpisodeTrace(
        objects=tuple(env.config.scene.objects), target=t, qpos=stack("qpos"), mocap_pos=stack("mocap_pos"),
        mocap_quat=stack("mocap_quat"), object_pos=stack("object_pos"), object_quat=stack("object_quat"),
        ee=stack("ee"), taxel_pos=stack("taxel_pos"), taxel_reading=stack("taxel_reading"),
        cloud=[np.asarray(r["points"])[: int(r["count"])] for r in rows],
        voxel_centres=[centres(r["visited"]) for r in rows],
        series={k: np.array([float(r["metrics"][k]) for r in rows]) for k in SERIES if k in rows[0]["metrics"]},
        reconstruction=np.asarray(recon)[np.asarray(mask)], ground_truth=gt, outcome=outcome,
        control_dt_s=env.config.scene.control_dt_s,
    )  # fmt: skip
