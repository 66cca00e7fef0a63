"""Chamfer-L2 distance (the TACTFUL paper's definition), masked and memory-bounded.

Chamfer(P, Q) = mean_{p in P} min_{q in Q} ||p - q||_2 + mean_{q in Q} min_{p in P} ||q - p||_2,
Euclidean (not squared), in metres. Point sets are fixed-size arrays with boolean masks.

Memory: nearest-neighbour distances are computed over tiles of `chunk` x `chunk` points with a
running minimum (`lax.scan` over tiles of the target), so a single call never holds more than
`chunk * chunk` distances per batch element. `chunk=None` is the all-pairs form: one min-reduction
over the [N, M] distances, which XLA fuses on the GPU (the distances are never stored; fastest
there, no loops) but may materialise on the CPU (memory O(N M)). `naive_chamfer_distance` is that
form, kept under its own name for benchmarks.

Empty sets: the mean over an empty source set is 0; the distance *to* an empty target set is
`empty_value` (default `inf`), so `chamfer_distance` of a non-empty and an empty cloud is
`empty_value`, of two empty clouds 0. The result is never NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ChamferResult:
    """Chamfer-L2 and its two one-way terms, in metres."""

    total: jax.Array  # p_to_q + q_to_p
    p_to_q: jax.Array  # mean over valid p of the distance to the nearest valid q
    q_to_p: jax.Array  # mean over valid q of the distance to the nearest valid p


def _pad_to(x: jax.Array, n: int, value) -> jax.Array:
    pad = n - x.shape[0]
    if pad == 0:
        return x
    widths = [(0, pad)] + [(0, 0)] * (x.ndim - 1)
    return jnp.pad(x, widths, constant_values=value)


def _check_cloud(name: str, x: jax.Array, mask: jax.Array | None) -> jax.Array:
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [N, 3] (vmap for batches), got {x.shape}")
    if mask is None:
        return jnp.ones(x.shape[0], dtype=bool)
    if mask.shape != x.shape[:1]:
        raise ValueError(f"{name}_mask must have shape {x.shape[:1]}, got {mask.shape}")
    return mask.astype(bool)


def nearest_distance(
    p: jax.Array,
    q: jax.Array,
    q_mask: jax.Array | None = None,
    chunk: int | None = 256,
    q_count: jax.Array | None = None,
) -> jax.Array:
    """Distance from every point of `p` to its nearest valid point of `q`.

    Args:
      p: [N, 3] query points (m).
      q: [M, 3] target points (m).
      q_mask: [M] validity of q (default all valid).
      chunk: tile size; memory per call is O(chunk^2). None: all pairs at once (see module docstring).
      q_count: [] int, optional: q's valid points all lie in its first `q_count` rows (a point
        buffer's count; the caller guarantees it). The tiled search then stops after the tiles
        that hold them (under `vmap`, after the batch's largest count), so a buffer's unfilled
        capacity costs nothing. Ignored with chunk=None.

    Returns:
      [N] distances in metres; `inf` where q has no valid point.
    """
    q_mask = _check_cloud("q", q, q_mask)
    _check_cloud("p", p, None)
    if chunk is None:
        return _naive_nearest(p, q, q_mask)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 or None, got {chunk}")
    n, m = p.shape[0], q.shape[0]
    cp, cq = min(chunk, n), min(chunk, m)
    n_pad, m_pad = -(-n // cp) * cp, -(-m // cq) * cq
    # Centre on the target's valid mean: keeps float32 differences well conditioned far from the origin.
    centre = jnp.sum(jnp.where(q_mask[:, None], q, 0.0), axis=0) / jnp.maximum(jnp.sum(q_mask), 1)
    p_tiles = _pad_to(p - centre, n_pad, 0.0).reshape(n_pad // cp, cp, 3)
    q_tiles = _pad_to(q - centre, m_pad, 0.0).reshape(m_pad // cq, cq, 3)
    mask_tiles = _pad_to(q_mask, m_pad, False).reshape(m_pad // cq, cq)

    def tile_min(best_sq, pt, qt, mt):
        d2 = jnp.sum((pt[:, None, :] - qt[None, :, :]) ** 2, axis=-1)
        d2 = jnp.where(mt[None, :], d2, jnp.inf)
        return jnp.minimum(best_sq, jnp.min(d2, axis=1))

    if q_count is None:  # a scan over every tile: reverse-differentiable, unlike the while loop below

        def per_p_tile(pt):
            body = lambda best_sq, qm: (tile_min(best_sq, pt, *qm), None)  # noqa: E731
            return jax.lax.scan(body, jnp.full((cp,), jnp.inf, p.dtype), (q_tiles, mask_tiles))[0]

    else:
        # The batch's largest count, unbatched: the loop's trip count and tile index stay scalars
        # under `vmap` (a per-scene trip count turns the index into a gather and every carry into a
        # select; that loop took XLA 238 s to compile on an H100 inside the task's scoring).
        n_tiles = _batch_max(jnp.minimum(-(-jnp.asarray(q_count, jnp.int32) // cq), m_pad // cq))

        def per_p_tile(pt):
            def body(carry):
                i, best_sq = carry
                tile = lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False)  # noqa: E731  (a slice, not a gather)
                return i + 1, tile_min(best_sq, pt, tile(q_tiles), tile(mask_tiles))

            init = (jnp.zeros((), jnp.int32), jnp.full((cp,), jnp.inf, p.dtype))
            return jax.lax.while_loop(lambda c: c[0] < n_tiles, body, init)[1]

    best_sq = jax.lax.map(per_p_tile, p_tiles).reshape(n_pad)[:n]
    return jnp.sqrt(best_sq)


@jax.custom_batching.custom_vmap
def _batch_max(x: jax.Array) -> jax.Array:
    """x itself; under `vmap` (at every level), its maximum over the batch, unbatched."""
    return x


@_batch_max.def_vmap
def _batch_max_vmap(axis_size, in_batched, x):
    return _batch_max(jnp.max(x, axis=0) if in_batched[0] else x), False


def _one_way(src, src_mask, dst, dst_mask, empty_value, nearest):
    d = nearest(src, dst, dst_mask)
    d = jnp.where(jnp.any(dst_mask), d, empty_value)
    count = jnp.sum(src_mask)
    total = jnp.sum(jnp.where(src_mask, d, 0.0))
    return jnp.where(count > 0, total / jnp.maximum(count, 1), 0.0)


def _chamfer(p, q, p_mask, q_mask, empty_value, nearest) -> ChamferResult:
    p_mask = _check_cloud("p", p, p_mask)
    q_mask = _check_cloud("q", q, q_mask)
    p_to_q = _one_way(p, p_mask, q, q_mask, empty_value, nearest)
    q_to_p = _one_way(q, q_mask, p, p_mask, empty_value, nearest)
    return ChamferResult(total=p_to_q + q_to_p, p_to_q=p_to_q, q_to_p=q_to_p)


def chamfer_distance(
    p: jax.Array,
    q: jax.Array,
    p_mask: jax.Array | None = None,
    q_mask: jax.Array | None = None,
    *,
    chunk: int | None = 256,
    empty_value: float = float("inf"),
) -> ChamferResult:
    """Chamfer-L2 between two masked clouds (paper's definition, not squared), in metres.

    Args:
      p: [N, 3] points (m); q: [M, 3] points (m).
      p_mask, q_mask: [N], [M] validity masks (default all valid).
      chunk: tile size of the nearest-neighbour search (memory O(chunk^2) per cloud pair); None:
        all pairs in one fused reduction (see the module docstring).
      empty_value: distance to an empty target set (see module docstring).
    """
    return _chamfer(p, q, p_mask, q_mask, empty_value, lambda a, b, m: nearest_distance(a, b, m, chunk))


def _naive_nearest(p, q, q_mask):
    d2 = jnp.sum((p[:, None, :] - q[None, :, :]) ** 2, axis=-1)
    return jnp.sqrt(jnp.min(jnp.where(q_mask[None, :], d2, jnp.inf), axis=1))


def naive_chamfer_distance(p, q, p_mask=None, q_mask=None, *, empty_value: float = float("inf")):
    """All-pairs Chamfer (`chamfer_distance` with chunk=None); the baseline for benchmarks."""
    return chamfer_distance(p, q, p_mask, q_mask, chunk=None, empty_value=empty_value)
