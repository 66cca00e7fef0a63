"""Fixed-capacity tactile point buffer with the paper's novelty rule.

A candidate point is *novel* when it is more than `min_dist_m` (5 mm in the paper) from every
stored point and from every novel candidate that precedes it in the same step (greedy, in
candidate order). Novel points are appended while capacity lasts; novel points that do not fit
are counted in `overflow` — never dropped silently.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from tactful_jax.geometry.chamfer import nearest_distance


@struct.dataclass
class PointBuffer:
    """Accumulated tactile cloud: `points[:count]` are valid."""

    points: jax.Array  # [C, 3] world positions (m); rows >= count are zero
    count: jax.Array  # [] int32, stored points
    overflow: jax.Array  # [] int32, novel points that did not fit

    @property
    def capacity(self) -> int:
        return self.points.shape[0]

    @property
    def mask(self) -> jax.Array:
        """[C] validity of each row."""
        return jnp.arange(self.capacity) < self.count


def make_point_buffer(capacity: int, dtype=jnp.float32) -> PointBuffer:
    """An empty buffer of `capacity` points."""
    if capacity < 1:
        raise ValueError(f"point buffer capacity must be >= 1, got {capacity}")
    return PointBuffer(
        points=jnp.zeros((capacity, 3), dtype),
        count=jnp.zeros((), jnp.int32),
        overflow=jnp.zeros((), jnp.int32),
    )


def _first_come_independent_set(conflict: jax.Array, valid: jax.Array) -> jax.Array:
    """Greedy-in-order selection: keep i if no kept j < i conflicts with it.

    Computed in parallel rounds (a candidate is decided once all conflicting earlier candidates
    are decided); gives exactly the sequential greedy result.
    """
    k = valid.shape[0]
    earlier = jnp.tril(jnp.ones((k, k), bool), -1)  # earlier[i, j]: j < i
    blocks = conflict & earlier & valid[None, :]

    def cond(carry):
        decided, _ = carry
        return ~jnp.all(decided)

    def body(carry):
        decided, kept = carry
        ready = ~decided & ~jnp.any(blocks & ~decided[None, :], axis=1)
        accept = ready & ~jnp.any(blocks & kept[None, :], axis=1)
        return decided | ready, kept | accept

    decided0 = ~valid
    _, kept = jax.lax.while_loop(cond, body, (decided0, jnp.zeros(k, bool)))
    return kept & valid


def insert_points(
    buffer: PointBuffer, candidates: jax.Array, mask: jax.Array, min_dist_m: float = 0.005, chunk: int = 256
) -> tuple[PointBuffer, jax.Array]:
    """Insert a step's candidate points.

    Args:
      buffer: the accumulated cloud.
      candidates: [K, 3] candidate world positions (m), e.g. active taxels.
      mask: [K] which candidates are real.
      min_dist_m: novelty radius (m).
      chunk: tile size for the distance search against the buffer.

    Returns:
      (new buffer, number of novel points [] int32). Novel points beyond capacity are counted
      in the returned buffer's `overflow`.
    """
    if candidates.ndim != 2 or candidates.shape[-1] != 3:
        raise ValueError(f"candidates must have shape [K, 3], got {candidates.shape}")
    if mask.shape != candidates.shape[:1]:
        raise ValueError(f"mask must have shape {candidates.shape[:1]}, got {mask.shape}")
    mask = mask.astype(bool)
    far = nearest_distance(candidates, buffer.points, buffer.mask, chunk, q_count=buffer.count) > min_dist_m
    pair_d2 = jnp.sum((candidates[:, None, :] - candidates[None, :, :]) ** 2, axis=-1)
    conflict = pair_d2 <= min_dist_m**2
    novel = _first_come_independent_set(conflict, mask & far)
    num_new = jnp.sum(novel).astype(jnp.int32)
    slot = buffer.count + jnp.cumsum(novel) - 1
    fits = novel & (slot < buffer.capacity)
    index = jnp.where(fits, slot, buffer.capacity)  # out-of-range rows are dropped by the scatter
    points = buffer.points.at[index].set(candidates.astype(buffer.points.dtype), mode="drop")
    stored = jnp.sum(fits).astype(jnp.int32)
    new = buffer.replace(points=points, count=buffer.count + stored, overflow=buffer.overflow + num_new - stored)
    return new, num_new
