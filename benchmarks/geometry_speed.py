"""Throughput of the geometry kernels at many scenes, against naive all-pairs versions.

Metrics: chamfer_ms, point_insert_ms, voxel_update_ms (median per batched call), each with
`method` tiled (ours) or naive.

  python benchmarks/geometry_speed.py --batch 16 --points 512          # CPU
  python benchmarks/geometry_speed.py --batch 4096 --points 2048       # GPU
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _common import emit, timed  # noqa: E402

from tactful_jax.geometry import (  # noqa: E402
    VoxelGridSpec,
    chamfer_distance,
    insert_points,
    make_point_buffer,
    make_voxel_grid,
    mark_voxels,
    naive_chamfer_distance,
)


def naive_insert(buffer, cand, mask, min_dist):
    """All-pairs distances to the buffer, then a sequential greedy scan over candidates."""
    d2 = jnp.sum((cand[:, None] - buffer.points[None]) ** 2, -1)
    far = jnp.all(jnp.where(buffer.mask[None], d2 > min_dist**2, True), axis=1) & mask

    def body(kept, i):
        close = jnp.sum((cand - cand[i]) ** 2, -1) <= min_dist**2
        ok = far[i] & ~jnp.any(close & kept)
        return kept.at[i].set(ok), None

    kept, _ = jax.lax.scan(body, jnp.zeros(cand.shape[0], bool), jnp.arange(cand.shape[0]))
    return jnp.sum(kept)


def naive_voxels(spec, visited, point):
    """Compare the point against every voxel's bounds (O(V) per scene)."""
    shape = spec.shape
    idx = jnp.arange(spec.num_voxels)
    ijk = jnp.stack([idx // (shape[1] * shape[2]), (idx // shape[2]) % shape[1], idx % shape[2]], -1)
    lo = jnp.asarray(spec.lower_m) + ijk * spec.resolution_m
    inside = jnp.all((point >= lo) & (point < lo + spec.resolution_m), -1)
    return visited | inside, jnp.sum(inside & ~visited)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--candidates", type=int, default=128)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    b, n = args.batch, args.points
    key = jax.random.PRNGKey(0)
    kp, kq, kc, kv = jax.random.split(key, 4)
    p = jax.random.normal(kp, (b, n, 3)) * 0.05 + jnp.array([0.7, 0.0, 0.05])
    q = jax.random.normal(kq, (b, n, 3)) * 0.05 + jnp.array([0.7, 0.0, 0.05])
    mask = jnp.arange(n) < (3 * n // 4)
    pm = jnp.broadcast_to(mask, (b, n))
    chamfer = {
        "tiled": jax.jit(jax.vmap(lambda a, c, m: chamfer_distance(a, c, m, m).total)),
        "naive": jax.jit(jax.vmap(lambda a, c, m: naive_chamfer_distance(a, c, m, m).total)),
    }
    for method, fn in chamfer.items():
        try:
            _, t, _ = timed(fn, p, q, pm, repeats=5)
            emit(
                "geometry_speed",
                "chamfer_ms",
                round(t * 1e3, 3),
                "ms",
                args.out,
                batch=b,
                points=n,
                method=method,
            )
        except Exception as e:  # noqa: BLE001 - an out-of-memory naive version is a result too
            emit("geometry_speed", "chamfer_ms", None, "ms", args.out, batch=b, points=n, method=method,
                 error=type(e).__name__ + ": " + str(e)[:160])  # fmt: skip

    # Voxels before the point buffer: the naive insert's sequential scan is the slow one, so a
    # time-boxed GPU slot still measures the voxels (it did not, once).
    spec = VoxelGridSpec(lower_m=(0.45, -0.2, 0.0), upper_m=(0.95, 0.2, 0.3), resolution_m=0.01)
    grids = jax.vmap(lambda _: make_voxel_grid(spec))(jnp.arange(b))
    ee = jax.random.uniform(kv, (b, 3), minval=jnp.array([0.45, -0.2, 0.0]), maxval=jnp.array([0.95, 0.2, 0.3]))
    voxel = {
        "indexed": jax.jit(jax.vmap(lambda g, x: mark_voxels(spec, g, x[None]))),
        "naive": jax.jit(jax.vmap(lambda g, x: naive_voxels(spec, g.visited, x))),
    }
    for method, fn in voxel.items():
        _, t, _ = timed(fn, grids, ee, repeats=5)
        emit("geometry_speed", "voxel_update_ms", round(t * 1e3, 3), "ms", args.out, batch=b,
             voxels=spec.num_voxels, method=method)  # fmt: skip

    # Point buffer: capacity n, half full, K candidates per scene (a step's active taxels).
    k = args.candidates
    # (filled directly: inserting n/2 points at once would build [B, n/2, n/2] pair distances)
    half = jnp.arange(n) < n // 2
    buf = jax.vmap(lambda pts: make_point_buffer(n).replace(points=jnp.where(half[:, None], pts, 0.0),
                                                          count=jnp.int32(n // 2)))(p)  # fmt: skip
    cand = q[:, :k] * 0.2 + jnp.array([0.56, 0.0, 0.04])
    cmask = jnp.ones((b, k), bool)
    inserts = {
        "tiled": jax.jit(jax.vmap(lambda bb, c, m: insert_points(bb, c, m, 0.005))),
        "naive": jax.jit(jax.vmap(lambda bb, c, m: naive_insert(bb, c, m, 0.005))),
    }
    for method, fn in inserts.items():
        _, t, _ = timed(fn, buf, cand, cmask, repeats=5)
        emit("geometry_speed", "point_insert_ms", round(t * 1e3, 3), "ms", args.out, batch=b, capacity=n,
             candidates=k, method=method)  # fmt: skip


if __name__ == "__main__":
    main()
