"""A static press of the index fingertip onto a cube: the calibration case of the taxel model.

Used by the taxel tests and `benchmarks/taxel_speed.py` to compare the taxel force sum against
MuJoCo C's normal contact force (`mj_contactForce`) over a sweep of press depths.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from tactful_jax.sim import hand
from tactful_jax.sim.scene import TOOL_DOWN_QUAT, Scene

CURLED = {"thumb_rot": 1.2, "thumb_bend": 0.5, "middle": 1.2, "ring": 1.2, "little": 1.2, "index": 0.0}


def fingertip_press(scene: Scene, depths_m, n_steps: int = 200):
    """Straight index fingertip over the centre of the scene's first object (a cube at rest on the
    floor at (0.70, 0)), the other fingers curled away, the mocap target `depth` below touch.

    Returns (MuJoCo C datas after `n_steps` physics steps, one per depth; the MJX start data
    batched over depths; n_steps) — step the MJX batch with `sim.physics_steps`.
    """
    m = scene.mj_model
    if scene.config.objects[0] != "cube":
        raise ValueError(f"the press case needs a cube as first object, got {scene.config.objects}")
    d = mujoco.MjData(m)
    adr = scene.object_qpos_adr[0]
    d.qpos[adr : adr + 7] = [0.70, 0.0, 0.0, 1, 0, 0, 0]
    for j, a in zip(hand.ACTUATOR_JOINTS, hand.HAND_ACTUATORS, strict=True):
        d.ctrl[m.actuator(a).id] = CURLED[a]
        d.qpos[m.jnt_qposadr[m.joint(j).id]] = CURLED[a]
    for f in ("middle", "ring", "little"):
        d.qpos[m.jnt_qposadr[m.joint(f"{f}_j2").id]] = hand.FINGER_COUPLING * CURLED[f]
    for k, c in zip((2, 3), hand.THUMB_COUPLING, strict=True):
        d.qpos[m.jnt_qposadr[m.joint(f"thumb_j{k}").id]] = c * CURLED["thumb_bend"]
    # TOOL_DOWN turns pi about world x: hand x is world x, so the index is FINGER_X from the flange.
    reach = hand.FINGER_BASE_Z_M + sum(hand.FINGER_LEN_M["index"]) + hand.FINGER_RADIUS_M[1]
    flange = np.array([0.70 - hand.FINGER_X_M["index"], 0.0, 0.06 + reach])
    a = scene.hand_qpos_adr
    d.qpos[a : a + 7] = np.concatenate([flange, TOOL_DOWN_QUAT])
    d.mocap_pos[scene.mocap_id], d.mocap_quat[scene.mocap_id] = flange, TOOL_DOWN_QUAT
    mujoco.mj_forward(m, d)
    c_datas = []
    for depth in depths_m:
        dc = mujoco.MjData(m)
        dc.qpos[:], dc.ctrl[:] = d.qpos, d.ctrl
        dc.mocap_pos[scene.mocap_id], dc.mocap_quat[scene.mocap_id] = flange - [0, 0, depth], TOOL_DOWN_QUAT
        mujoco.mj_forward(m, dc)
        for _ in range(n_steps):
            mujoco.mj_step(m, dc)
        c_datas.append(dc)
    if scene.warp_blank is None:
        d0 = mjx.put_data(m, d)
    else:  # Warp data comes from the scene's blank (its contact buffer is the batch's)
        fields = ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat")
        d0 = scene.warp_blank.replace(**{f: jnp.asarray(getattr(d, f), jnp.float32) for f in fields})
    mid = scene.mocap_id
    batch = jax.vmap(lambda z: d0.replace(mocap_pos=d0.mocap_pos.at[mid, 2].add(-z)))(jnp.asarray(depths_m))
    return c_datas, batch, n_steps


def c_link_normal_force(m: mujoco.MjModel, d: mujoco.MjData, body: int) -> float:
    """MuJoCo C's total normal contact force (N) on a body."""
    total, f = 0.0, np.zeros(6)
    for i in range(d.ncon):
        g = d.contact[i].geom
        if body in (m.geom_bodyid[g[0]], m.geom_bodyid[g[1]]):
            mujoco.mj_contactForce(m, d, i, f)
            total += f[0]
    return total
