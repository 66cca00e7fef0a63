"""Split a tactile cloud into object clusters (objects in the bin are apart).

Single-linkage clustering at a radius: two points belong to one cluster when a chain of points,
each within `radius_m` of the next, joins them (connected components of the radius graph).
Computed by min-label propagation with pointer jumping in a `lax.while_loop`: fixed shapes,
jit- and vmap-friendly. It holds the N x N adjacency, so it is meant for clouds of a few
thousand points (the env's buffer), not for dense completions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Clusters:
    """The largest `max_clusters` clusters, biggest first."""

    labels: jax.Array  # [N] int32 cluster rank per point (0 = biggest), -1 for masked / dropped
    masks: jax.Array  # [K, N] bool membership
    sizes: jax.Array  # [K] int32 points per cluster (0 for unused slots)
    count: jax.Array  # [] int32 clusters found with >= min_points (may exceed K)
    dropped: jax.Array  # [] int32 clusters found beyond K (their points have label -1): never silent


def connected_components(points: jax.Array, mask: jax.Array, radius_m: float) -> jax.Array:
    """Component id per point: the smallest index in its component; N for masked points."""
    n = points.shape[0]
    d2 = jnp.sum((points[:, None] - points[None]) ** 2, axis=-1)
    adj = (d2 <= radius_m**2) & mask[:, None] & mask[None]
    init = jnp.where(mask, jnp.arange(n), n)

    def step(labels):
        nb = jnp.min(jnp.where(adj, labels[None, :], n), axis=1)
        labels = jnp.where(mask, jnp.minimum(labels, nb), n)
        padded = jnp.concatenate([labels, jnp.array([n])])
        return padded[labels]  # pointer jumping: follow the label's own label

    def cond(carry):
        old, new = carry
        return jnp.any(old != new)

    def body(carry):
        _, new = carry
        return new, step(new)

    _, labels = jax.lax.while_loop(cond, body, (init, step(init)))
    return labels


def cluster_points(
    points: jax.Array, mask: jax.Array, radius_m: float = 0.02, max_clusters: int = 8, min_points: int = 1
) -> Clusters:
    """Clusters of a masked cloud [N, 3], ranked by size; clusters smaller than `min_points` are
    ignored (counted neither in `count` nor `dropped`; their points get label -1)."""
    if points.ndim != 2 or points.shape[-1] != 3 or mask.shape != points.shape[:1]:
        raise ValueError(f"cluster_points wants points [N, 3] and mask [N], got {points.shape}, {mask.shape}")
    n = points.shape[0]
    comp = connected_components(points, mask, radius_m)
    sizes_by_root = jnp.zeros(n + 1, jnp.int32).at[comp].add(1)[:n]
    sizes_by_root = jnp.where(sizes_by_root >= min_points, sizes_by_root, 0)
    order = jnp.argsort(-sizes_by_root, stable=True)  # roots, biggest first
    k = min(max_clusters, n)
    top_roots = order[:k]
    top_sizes = sizes_by_root[top_roots]
    count = jnp.sum(sizes_by_root > 0).astype(jnp.int32)
    rank_of_root = jnp.full(n + 1, -1, jnp.int32).at[top_roots].set(jnp.where(top_sizes > 0, jnp.arange(k), -1))
    labels = rank_of_root[comp]
    masks = labels[None, :] == jnp.arange(k)[:, None]
    if k < max_clusters:
        masks = jnp.concatenate([masks, jnp.zeros((max_clusters - k, n), bool)])
        top_sizes = jnp.concatenate([top_sizes, jnp.zeros(max_clusters - k, jnp.int32)])
    return Clusters(labels, masks, top_sizes, count, jnp.maximum(count - max_clusters, 0))
