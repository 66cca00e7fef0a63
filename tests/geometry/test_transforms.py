import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from tactful_jax.geometry.transforms import mat_to_quat, quat_to_mat


def _close_up_to_sign(q, ref, tol):
    err = np.minimum(np.abs(q - ref).max(-1), np.abs(q + ref).max(-1))
    assert np.all(np.isfinite(q)), f"{np.isnan(q).any(-1).sum()} NaN quaternions"
    assert err.max() < tol, f"max error {err.max()} ({(err > tol).sum()} of {len(err)} above {tol})"


def test_mat_to_quat_matches_scipy_everywhere_and_near_half_turns():
    """A hand pointing down is a half turn about a horizontal axis: where w -> 0 and taking each
    component's sign from the off-diagonals gave NaN or flipped signs (DAgger's NaN labels)."""
    rng = np.random.default_rng(0)
    axis = rng.normal(size=(4000, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([rng.uniform(0, np.pi, 2000), np.pi - 10 ** rng.uniform(-8, -1, 2000)])
    exact = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3),
             Rotation.from_rotvec(np.pi * np.array([1, 1, 0]) / np.sqrt(2)).as_matrix()]  # fmt: skip
    m = np.concatenate([Rotation.from_rotvec(axis * angle[:, None]).as_matrix(), exact]).astype(np.float32)
    q = np.asarray(mat_to_quat(jnp.asarray(m)))
    ref = Rotation.from_matrix(m.astype(np.float64)).as_quat()[:, [3, 0, 1, 2]]
    _close_up_to_sign(q, ref, 1e-5)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.asarray(quat_to_mat(jnp.asarray(q))), m, atol=1e-5)
