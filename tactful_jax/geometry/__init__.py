"""Pure, jitted geometry: Chamfer distance, tactile point buffer, voxel grid, rotations.

Nothing here knows about the simulator; every function is batched with `jax.vmap`.
"""

from tactful_jax.geometry.chamfer import (
    ChamferResult,
    chamfer_distance,
    naive_chamfer_distance,
    nearest_distance,
)
from tactful_jax.geometry.point_buffer import PointBuffer, insert_points, make_point_buffer
from tactful_jax.geometry.transforms import (
    axis_angle_to_quat,
    mat_to_quat,
    quat_conj,
    quat_mul,
    quat_rotate,
    quat_to_axis_angle,
    quat_to_mat,
)
from tactful_jax.geometry.voxels import VoxelGrid, VoxelGridSpec, make_voxel_grid, mark_voxels, voxel_index

__all__ = [
    "ChamferResult",
    "PointBuffer",
    "VoxelGrid",
    "VoxelGridSpec",
    "axis_angle_to_quat",
    "chamfer_distance",
    "insert_points",
    "make_point_buffer",
    "make_voxel_grid",
    "mark_voxels",
    "mat_to_quat",
    "naive_chamfer_distance",
    "nearest_distance",
    "quat_conj",
    "quat_mul",
    "quat_rotate",
    "quat_to_axis_angle",
    "quat_to_mat",
    "voxel_index",
]
