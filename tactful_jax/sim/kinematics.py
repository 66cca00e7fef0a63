"""Forward kinematics of the hand's taxels from what the robot reads: hand pose and joint angles.

A real robot knows where its taxels are from its own joint readings and kinematic model, not from a
simulator. `taxel_positions` is that computation in JAX: the hand's tree (palm, 5 fingers; the
distal joints follow their actuated joint through the hand's couplings) walked from the palm's
pose, with the body offsets, joint axes and couplings (the model's joint equalities) read once
from the compiled scene. It is what the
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


def _joint_sources(m: mujoco.MjModel) -> dict[int, tuple[int, float]]:
    """Joint id -> (actuated angle index, coef): the actuated joints themselves (coef 1) and the
    joints the model's linear joint equalities couple to them (the hand's distal joints)."""
    actuated = {m.joint(j).id: i for i, j in enumerate(hand_lib.ACTUATOR_JOINTS)}
    sources = {j: (i, 1.0) for j, i in actuated.items()}
    for e in range(m.neq):
        if m.eq_type[e] != mujoco.mjtEq.mjEQ_JOINT or m.eq_obj2id[e] not in actuated:
            continue
        poly = m.eq_data[e][:5]
        if poly[0] != 0 or np.any(poly[2:] != 0):
            raise ValueError(f"joint equality {e} is not a linear coupling through zero: {poly}")
        sources[int(m.eq_obj1id[e])] = (actuated[int(m.eq_obj2id[e])], float(poly[1]))
    return sources


def make_hand_kinematics(mj_model: mujoco.MjModel) -> HandKinematics:
    """Read the hand's tree (offsets, hinge axes, couplings) from a compiled scene (or hand) model."""
    m = mj_model
    ids = [m.body(b).id for b in hand_lib.HAND_BODIES]
    index = {b: i for i, b in enumerate(ids)}
    if m.jnt_bodyid[m.joint("hand_free").id] != ids[0]:
        raise ValueError("the hand's free joint is not on its palm: the tree's root is not the palm")
    ee_site = m.site("ee_center").id
    if m.site_bodyid[ee_site] != ids[0]:
        raise ValueError("the end-effector site is not on the palm")
    joint_source = _joint_sources(m)
    parent, joints, axis, pos, source, coef = [], [], [], [], [], []
    for i, b in enumerate(ids):
        parent.append(-1 if i == 0 else index[int(m.body_parentid[b])])
        mine = []
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                continue
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or j not in joint_source:
                raise ValueError(f"hand joint {m.joint(j).name} is not a hinge driven by an actuated joint")
            src, c = joint_source[j]
            mine.append(len(axis))
            axis.append(m.jnt_axis[j])
            pos.append(m.jnt_pos[j])
            source.append(src)
            coef.append(c)
        joints.append(tuple(mine))
    layout = hand_lib.load_taxel_layout(mjcf_path("rh56_taxels.csv"))
    body_of = {name: i for i, name in enumerate(hand_lib.HAND_BODIES)}
    return HandKinematics(
        parent=tuple(parent),
        body_pos=np.array([m.body_pos[b] for b in ids], np.float32),
        body_quat=np.array([m.body_quat[b] for b in ids], np.float32),
        joints=tuple(joints),
        jnt_axis=np.array(axis, np.float32),
        jnt_pos=np.array(pos, np.float32),
        jnt_source=np.array(source, np.int32),
        jnt_coef=np.array(coef, np.float32),
        ee_offset_m=np.array(m.site_pos[ee_site], np.float32),
        taxel_link=np.array([body_of[link] for link in layout.link], np.int32),
        taxel_pos_local_m=layout.pos_m.astype(np.float32),
        taxel_normal_local=layout.normal.astype(np.float32),
    )


def link_actuators(kin: HandKinematics, num_actuated: int = len(hand_lib.ACTUATOR_JOINTS)) -> np.ndarray:
    """[B, A] bool: which actuated angles move each link (those driving a joint on its path from
    the palm). The palm is moved by none; the index's distal link by the index's angle alone."""
    out = np.zeros((len(kin.parent), num_actuated), bool)
    for i, p in enumerate(kin.parent):
        if p >= 0:
            out[i] = out[p]
        for j in kin.joints[i]:
            out[i, kin.jnt_source[j]] = True
    return out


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
