"""UR10e arm: published DH kinematics, limits and masses; FK, geometric Jacobian and damped IK in JAX.

Standard DH (Universal Robots' published values), frame i from frame i-1:
  T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i). The tool flange is frame 6 and the hand frame.

The simulated scene does not step the arm's links (their depth would slow MJX); the arm's joint
angles follow the commanded hand pose through `solve_ik`, and its links are checked
kinematically (`link_capsules`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tactful_jax.geometry.transforms import mat_to_quat, quat_to_axis_angle, quat_to_mat

DH_D_M = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])
DH_A_M = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])
DH_ALPHA_RAD = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
JOINT_LOWER_RAD = np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
JOINT_UPPER_RAD = -JOINT_LOWER_RAD
MAX_SPEED_RAD_S = np.array([2.0944, 2.0944, 3.1416, 3.1416, 3.1416, 3.1416])  # 120, 120, 180 deg/s ...
LINK_MASS_KG = np.array([7.369, 13.051, 3.989, 2.1, 1.98, 0.615])
# Collision radii of the capsules between consecutive frame origins (m), for safety checks.
LINK_RADIUS_M = np.array([0.09, 0.075, 0.06, 0.05, 0.05, 0.045])

# Tool-down configuration above the bin; the IK seed.
HOME_Q_RAD = np.array([2.8902, -1.5167, 1.9231, -1.9772, -1.5708, -1.8222])  # flange (0.7, 0, 0.45)


def _dh(q, d, a, alpha):
    cq, sq, ca, sa = jnp.cos(q), jnp.sin(q), jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(q), jnp.ones_like(q)
    return jnp.stack(
        [
            jnp.stack([cq, -sq * ca, sq * sa, a * cq]),
            jnp.stack([sq, cq * ca, -cq * sa, a * sq]),
            jnp.stack([zero, sa * one, ca * one, d * one]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def frames(q: jax.Array) -> jax.Array:
    """[7, 4, 4] homogeneous transforms of frames 0 (base) .. 6 (flange) for joint angles q [6]."""
    ts = [jnp.eye(4, dtype=q.dtype)]
    for i in range(6):
        ts.append(ts[-1] @ _dh(q[i], DH_D_M[i], DH_A_M[i], DH_ALPHA_RAD[i]).astype(q.dtype))
    return jnp.stack(ts)


def flange_pose(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(position [3] m, quaternion [4]) of the tool flange in the arm base frame."""
    t = frames(q)[-1]
    return t[:3, 3], mat_to_quat(t[:3, :3])


def jacobian(q: jax.Array) -> jax.Array:
    """[6, 6] geometric Jacobian of the flange: rows (v, omega) in the base frame."""
    t = frames(q)
    p_e = t[-1, :3, 3]
    z = t[:-1, :3, 2]
    p = t[:-1, :3, 3]
    jv = jnp.cross(z, p_e - p)
    return jnp.concatenate([jv.T, z.T], axis=0)


def pose_error(q: jax.Array, target_pos: jax.Array, target_quat: jax.Array) -> jax.Array:
    """[6] (position error m, rotation-vector error rad) from the flange to the target, base frame."""
    t = frames(q)[-1]
    r_err = quat_to_mat(target_quat) @ t[:3, :3].T
    return jnp.concatenate([target_pos - t[:3, 3], quat_to_axis_angle(mat_to_quat(r_err))])


def joint_limits(dtype) -> tuple[np.ndarray, np.ndarray]:
    """Joint limits rounded inwards to `dtype`, so that clipped angles never exceed the published ones."""
    dtype = np.dtype(dtype)
    lower, upper = JOINT_LOWER_RAD.astype(dtype), JOINT_UPPER_RAD.astype(dtype)
    lower = np.where(lower < JOINT_LOWER_RAD, np.nextafter(lower, np.zeros_like(lower)), lower)
    upper = np.where(upper > JOINT_UPPER_RAD, np.nextafter(upper, np.zeros_like(upper)), upper)
    return lower, upper


def solve_ik(
    q: jax.Array,
    target_pos: jax.Array,
    target_quat: jax.Array,
    iterations: int = 3,
    damping: float = 1e-3,
    max_step_rad: jax.Array | float = np.inf,
) -> jax.Array:
    """Damped least-squares IK from q towards a flange pose.

    Each iteration solves dq = J^T (J J^T + damping^2 I)^-1 e; the total change is clipped per
    joint to `max_step_rad` (speed limit x control period) and the result to the joint limits.
    """
    lower, upper = joint_limits(q.dtype)
    q0 = q

    def body(qi, _):
        e = pose_error(qi, target_pos, target_quat)
        j = jacobian(qi)
        dq = j.T @ jnp.linalg.solve(j @ j.T + damping**2 * jnp.eye(6, dtype=q.dtype), e)
        qi = jnp.clip(q0 + jnp.clip(qi + dq - q0, -max_step_rad, max_step_rad), lower, upper)
        return qi, None

    q, _ = jax.lax.scan(body, q, None, length=iterations)
    return q


def link_capsules(q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Capsules between consecutive DH frame origins: (start [6, 3], end [6, 3], radius [6]) m."""
    p = frames(q)[:, :3, 3]
    return p[:-1], p[1:], jnp.asarray(LINK_RADIUS_M, q.dtype)


def ur10e_xml() -> str:
    """A MuJoCo model of the arm built from the same DH table (for rendering and for checking FK)."""
    lines = ['<mujoco model="ur10e">',
             "  <!-- Generated by `tactful build-assets` from tactful_jax/sim/ur10e.py; do not edit. -->",
             '  <compiler angle="radian"/>',
             '  <default><geom type="capsule" contype="0" conaffinity="0" rgba="0.6 0.65 0.7 1"/>'
             '<joint damping="5" armature="0.1"/></default>',
             "  <worldbody>", '    <body name="ur_base">',
             '      <geom type="cylinder" size="0.09 0.04" pos="0 0 0.04"/>']  # fmt: skip
    indent = "      "
    for i in range(6):
        lines.append(f'{indent}<body name="{JOINT_NAMES[i]}_link">')
        lines.append(
            f'{indent}  <joint name="{JOINT_NAMES[i]}" axis="0 0 1" '
            f'range="{JOINT_LOWER_RAD[i]:.6g} {JOINT_UPPER_RAD[i]:.6g}"/>'
        )
        lines.append(f'{indent}  <inertial pos="0 0 0" mass="{LINK_MASS_KG[i]:g}" diaginertia="0.01 0.01 0.01"/>')
        a, d, al = DH_A_M[i], DH_D_M[i], DH_ALPHA_RAD[i]
        # Child frame: Tz(d) Tx(a) Rx(alpha) from this joint's frame (after its rotation).
        child_pos = f"{a:.6g} 0 {d:.6g}"
        quat = f"{np.cos(al / 2):.9g} {np.sin(al / 2):.9g} 0 0"
        if abs(a) + abs(d) > 0:
            lines.append(f'{indent}  <geom fromto="0 0 0 {a:.6g} 0 {d:.6g}" size="{LINK_RADIUS_M[i]:g}"/>')
        lines.append(f'{indent}  <frame pos="{child_pos}" quat="{quat}">')
        indent += "    "
    lines.append(f'{indent}<site name="flange" size="0.01"/>')
    for _ in range(6):
        indent = indent[:-4]
        lines.append(f"{indent}  </frame>")
        lines.append(f"{indent}</body>")
    lines += ["    </body>", "  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)
