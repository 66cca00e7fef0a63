"""Workspace voxel grid over the bin: which 1 cm voxels the end-effector centre has entered."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@dataclasses.dataclass(frozen=True)
class VoxelGridSpec:
    """Static grid geometry (closed over, not traced)."""

    lower_m: tuple[float, float, float]
    """Lower corner of the grid (world, m)."""
    upper_m: tuple[float, float, float]
    """Upper corner of the grid (world, m)."""
    resolution_m: float = 0.01
    """Voxel edge length (m); the paper uses 1 cm."""

    def __post_init__(self):
        if self.resolution_m <= 0:
            raise ValueError(f"voxel resolution must be > 0, got {self.resolution_m}")
        if any(u <= lo for lo, u in zip(self.lower_m, self.upper_m, strict=True)):
            raise ValueError(f"voxel grid bounds are empty: lower {self.lower_m}, upper {self.upper_m}")

    @property
    def shape(self) -> tuple[int, int, int]:
        ext = np.asarray(self.upper_m) - np.asarray(self.lower_m)
        return tuple(int(n) for n in np.ceil(ext / self.resolution_m - 1e-9))

    @property
    def num_voxels(self) -> int:
        return int(np.prod(self.shape))


@struct.dataclass
class VoxelGrid:
    """Visited flags, flattened C-order over `spec.shape`."""

    visited: jax.Array  # [V] bool
    outside: jax.Array  # [] int32, marked points that fell outside the grid

    @property
    def count(self) -> jax.Array:
        return jnp.sum(self.visited).astype(jnp.int32)


def make_voxel_grid(spec: VoxelGridSpec) -> VoxelGrid:
    return VoxelGrid(visited=jnp.zeros(spec.num_voxels, bool), outside=jnp.zeros((), jnp.int32))


def voxel_index(spec: VoxelGridSpec, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Flat voxel index of each point and whether it lies inside the grid.

    Args:
      points: [..., 3] world positions (m).

    Returns:
      (index [...] int32, inside [...] bool); index is 0 where outside.
    """
    shape = jnp.asarray(spec.shape)
    ijk = jnp.floor((points - jnp.asarray(spec.lower_m, points.dtype)) / spec.resolution_m).astype(jnp.int32)
    inside = jnp.all((ijk >= 0) & (ijk < shape), axis=-1)
    ijk = jnp.where(inside[..., None], ijk, 0)
    index = (ijk[..., 0] * shape[1] + ijk[..., 1]) * shape[2] + ijk[..., 2]
    return index, inside


def mark_voxels(
    spec: VoxelGridSpec, grid: VoxelGrid, points: jax.Array, mask: jax.Array | None = None
) -> tuple[VoxelGrid, jax.Array]:
    """Mark the voxels of `points` ([P, 3], e.g. P = 1 end-effector centre) as visited.

    Returns:
      (new grid, number of voxels visited for the first time [] int32). Points outside the grid
      mark nothing and are counted in `outside`.
    """
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [P, 3], got {points.shape}")
    if mask is None:
        mask = jnp.ones(points.shape[0], bool)
    index, inside = voxel_index(spec, points)
    use = mask & inside
    p = points.shape[0]
    same = (index[:, None] == index[None, :]) & use[None, :] & jnp.tril(jnp.ones((p, p), bool), -1)
    first = use & ~jnp.any(same, axis=1)
    new = first & ~grid.visited[index]
    visited = grid.visited.at[jnp.where(use, index, spec.num_voxels)].set(True, mode="drop")
    outside = grid.outside + jnp.sum(mask & ~inside).astype(jnp.int32)
    return grid.replace(visited=visited, outside=outside), jnp.sum(new).astype(jnp.int32)
