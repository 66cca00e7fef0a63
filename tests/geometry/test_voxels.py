import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.geometry import VoxelGridSpec, make_voxel_grid, mark_voxels


def test_matches_numpy_reference_along_random_trajectories():
    spec = VoxelGridSpec(lower_m=(0.45, -0.2, 0.0), upper_m=(0.95, 0.2, 0.3), resolution_m=0.01)
    assert spec.shape == (50, 40, 30)
    rng = np.random.default_rng(0)
    mark = jax.jit(lambda g, p: mark_voxels(spec, g, p))
    for _ in range(3):
        # Random walk that leaves the grid now and then.
        path = np.cumsum(rng.normal(scale=0.012, size=(300, 3)), axis=0) + [0.7, 0.0, 0.15]
        grid, seen, outside = make_voxel_grid(spec), set(), 0
        for x in path.astype(np.float32):
            ijk = np.floor((x - np.array(spec.lower_m, np.float32)) / np.float32(0.01)).astype(int)
            inside = bool(np.all(ijk >= 0) & np.all(ijk < spec.shape))
            expected_new = int(inside and tuple(ijk) not in seen)
            if inside:
                seen.add(tuple(ijk))
            else:
                outside += 1
            grid, new = mark(grid, jnp.asarray(x)[None])
            assert int(new) == expected_new
        assert int(grid.count) == len(seen)
        assert int(grid.outside) == outside


def test_several_points_in_one_voxel_count_once():
    spec = VoxelGridSpec(lower_m=(0, 0, 0), upper_m=(0.1, 0.1, 0.1), resolution_m=0.02)
    grid = make_voxel_grid(spec)
    pts = jnp.array([[0.001, 0.001, 0.001], [0.002, 0.003, 0.004], [0.05, 0.05, 0.05], [0.5, 0.5, 0.5]])
    grid, new = mark_voxels(spec, grid, pts)
    assert int(new) == 2 and int(grid.outside) == 1
    grid, new = mark_voxels(spec, grid, pts[:1])
    assert int(new) == 0


def test_bad_spec():
    with pytest.raises(ValueError, match="empty"):
        VoxelGridSpec(lower_m=(0, 0, 0), upper_m=(0.1, 0.0, 0.1))
    with pytest.raises(ValueError, match="resolution"):
        VoxelGridSpec(lower_m=(0, 0, 0), upper_m=(0.1, 0.1, 0.1), resolution_m=0.0)
