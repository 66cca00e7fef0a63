"""Rotations as unit quaternions [w, x, y, z] (MuJoCo's convention) and 3x3 matrices."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b of [..., 4] quaternions."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """[..., 4] unit quaternion -> [..., 3, 3] rotation matrix."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(r: jax.Array) -> jax.Array:
    """[..., 3, 3] rotation matrix -> [..., 4] unit quaternion with w >= 0 (Shepperd's method).

    Each of the four candidates divides by its own largest component; the one whose component is
    largest (trace, m00, m11 or m22 biggest) is taken, so near 180 degrees, where w -> 0, the result
    stays exact (taking each component's sign from the off-diagonals, as a branch-free formula
    does, gave NaN or flipped signs there: the hand pointing down is such a rotation)."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s21, s02, s10 = r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1]
    t = jnp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    cands = jnp.stack([
        jnp.stack([t[..., 0], d21, d02, d10], -1),
        jnp.stack([d21, t[..., 1], s10, s02], -1),
        jnp.stack([d02, s10, t[..., 2], s21], -1),
        jnp.stack([d10, s02, s21, t[..., 3]], -1),
    ], -2)  # fmt: skip  # [..., 4 candidates, 4]; candidate i is 4 q_i q
    best = jnp.argmax(t, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate [..., 3] vectors by [..., 4] quaternions."""
    return jnp.einsum("...ij,...j->...i", quat_to_mat(q), v)


def axis_angle_to_quat(rotvec: jax.Array) -> jax.Array:
    """[..., 3] rotation vector (axis * angle, rad) -> [..., 4] quaternion."""
    angle = jnp.linalg.norm(rotvec, axis=-1, keepdims=True)
    safe = jnp.where(angle > 1e-9, angle, 1.0)
    axis = rotvec / safe
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half), jnp.where(angle > 1e-9, axis * jnp.sin(half), 0.5 * rotvec)], -1)


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """[..., 4] quaternion -> [..., 3] rotation vector with angle in [0, pi]."""
    q = jnp.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = jnp.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * jnp.arctan2(s, q[..., :1])
    scale = jnp.where(s > 1e-9, angle / jnp.where(s > 1e-9, s, 1.0), 2.0)
    return v * scale
