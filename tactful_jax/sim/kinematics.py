"""Forward kinematics of the hand's taxels from what the robot reads: hand pose and joint angles.

A real robot knows where its taxels are from its own joint readings and kinematic model, not from a
simulator. `taxel_positions` is that computation in JAX: the hand's tree (palm, 5 fingers; the
distal joints follow their actuated joint through the hand's couplings) walked from the palm's
pose, with the body offsets and joint axes read once from the compiled scene. It is what the
heuristic uses to locate a contact (the policy observation has the end-effector pose and the six
actuated hand angles), and it matches MuJoCo's own kinematics of the scene (tested).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tactful_jax.assets import mjcf_path
from tactful_jax.geometry.transforms import axis_angle_to_quat, quat_mul, quat_to_mat
from tactful_jax.sim import hand as hand_lib

# Each hand joint's angle as coef * actuated angle (hand.ACTUATOR_JOINTS order).
_JOINT_SOURCE = {
    "thumb_rot": (0, 1.0),
    "thumb_j1": (1, 1.0),
    "thumb_j2": (1, hand_lib.THUMB_COUPLING[0]),
    "thumb_j3": (1, hand_lib.THUMB_COUPLING[1]),
    **{f"{f}_j1": (2 + i, 1.0) for i, f in enumerate(hand_lib.FINGERS)},
    **{f"{f}_j2": (2 + i, hand_lib.FINGER_COUPLING) for i, f in enumerate(hand_lib.FINGERS)},
}


@dataclasses.dataclass(frozen=True, eq=False)
class HandKinematics:
    """Static data of the hand's kinematic tree (bodies in `hand.HAND_BODIES` order)."""

    parent: tuple[int, ...]
    """Index of each body's parent in this tree; -1 for the palm (the tree's root)."""
    body_pos: np.ndarray  # [B, 3] offset in the parent's frame
    body_quat: np.ndarray  # [B, 4] [w, x, y, z] in the parent's frame
    joints: tuple[tuple[int, ...], ...]
    """Hinge joints of each body, in MuJoCo's order (indices into the jnt_* arrays)."""
    jnt_axis: np.ndarray  # [J, 3] in the body frame
    jnt_pos: np.ndarray  # [J, 3] anchor in the body frame
    jnt_source: np.ndarray  # [J] actuated angle driving the joint
    jnt_coef: np.ndarray  # [J] joint angle = coef * actuated angle
    ee_offset_m: np.ndarray  # [3] end-effector centre in the palm frame
    taxel_link: np.ndarray  # [T] body index of each taxel
    taxel_pos_local_m: np.ndarray  # [T, 3]
    taxel_normal_local: np.ndarray  # [T, 3]


def make_hand_kinematics(mj_model: mujoco.MjModel) -> HandKinematics:
    """Read the hand's tree from a compiled scene (or hand) model."""
    m = mj_model
    ids = [m.body(b).id for b in hand_lib.HAND_BODIES]
    index = {b: i for i, b in enumerate(ids)}
    if m.jnt_bodyid[m.joint("hand_free").id] != ids[0]:
        raise ValueError("the hand's free joint is not on its palm: the tree's root is not the palm")
    parent, joints, axis, pos, source, coef = [], [], [], [], [], []
    for i, b in enumerate(ids):
        parent.append(-1 if i == 0 else index[int(m.body_parentid[b])])
        mine = []
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                continue
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"hand joint {m.joint(j).name} is not a hinge")
            src, c = _JOINT_SOURCE[m.joint(j).name]
            mine.append(len(axis))
            axis.append(m.jnt_axis[j])
            pos.append(m.jnt_pos[j])
            source.append(src)
            coef.append(c)
        joints.append(tuple(mine))
    layout = hand_lib.load_taxel_layout(mjcf_path("rh56_taxels.csv"))
    body_of = {name: i for i, name in enumerate(hand_lib.HAND_BODIES)}
    ee = m.site_pos[m.site("ee_center").id] if m.site_bodyid[m.site("ee_center").id] == ids[0] else None
    if ee is None:
        raise ValueError("the end-effector site is not on the palm")
    return HandKinematics(
        parent=tuple(parent),
        body_pos=np.array([m.body_pos[b] for b in ids], np.float32),
        body_quat=np.array([m.body_quat[b] for b in ids], np.float32),
        joints=tuple(joints),
        jnt_axis=np.array(axis, np.float32),
        jnt_pos=np.array(pos, np.float32),
        jnt_source=np.array(source, np.int32),
        jnt_coef=np.array(coef, np.float32),
        ee_offset_m=np.array(ee, np.float32),
        taxel_link=np.array([body_of[link] for link in layout.link], np.int32),
        taxel_pos_local_m=layout.pos_m.astype(np.float32),
        taxel_normal_local=layout.normal.astype(np.float32),
    )


def link_poses(kin: HandKinematics, palm_pos: jax.Array, palm_quat: jax.Array, actuated: jax.Array):
    """World poses of the hand's bodies: (pos [B, 3], quat [B, 4]) from the palm's pose and the six
    actuated angles (rad, `hand.ACTUATOR_JOINTS` order); MuJoCo's hinge convention (rotation about
    the axis through the joint's anchor, applied after the body's offset)."""
    angles = jnp.asarray(kin.jnt_coef) * actuated[jnp.asarray(kin.jnt_source)]
    pos, quat = [], []
    for i, p in enumerate(kin.parent):
        if p < 0:
            x, q = palm_pos, palm_quat
        else:
            x = pos[p] + quat_to_mat(quat[p]) @ kin.body_pos[i]
            q = quat_mul(quat[p], jnp.asarray(kin.body_quat[i]))
        for j in kin.joints[i]:
            anchor = x + quat_to_mat(q) @ kin.jnt_pos[j]
            q = quat_mul(q, axis_angle_to_quat(jnp.asarray(kin.jnt_axis[j]) * angles[j]))
            x = anchor - quat_to_mat(q) @ kin.jnt_pos[j]
        pos.append(x)
        quat.append(q)
    return jnp.stack(pos), jnp.stack(quat)


def taxel_positions(kin: HandKinematics, palm_pos: jax.Array, palm_quat: jax.Array, actuated: jax.Array):
    """World positions [T, 3] and outward normals [T, 3] of every taxel."""
    pos, quat = link_poses(kin, palm_pos, palm_quat, actuated)
    rot = jax.vmap(quat_to_mat)(quat)[kin.taxel_link]  # [T, 3, 3]
    world = pos[kin.taxel_link] + jnp.einsum("tij,tj->ti", rot, kin.taxel_pos_local_m)
    return world, jnp.einsum("tij,tj->ti", rot, kin.taxel_normal_local)


def palm_from_ee(kin: HandKinematics, ee_pos: jax.Array, palm_rot: jax.Array) -> jax.Array:
    """The palm origin from the end-effector centre's world position and the palm's rotation [3, 3]."""
    return ee_pos - palm_rot @ kin.ee_offset_m
