import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.geometry import insert_points, make_point_buffer


def _reference_stream(steps, capacity, min_dist):
    """Straightforward NumPy version of the 5 mm rule: sequential, candidate by candidate."""
    stored, overflow, news = [], 0, []
    for cand, mask in steps:
        accepted = []
        for c, ok in zip(cand, mask, strict=True):
            if not ok:
                continue
            if any(np.linalg.norm(c - s) <= min_dist for s in stored + accepted):
                continue
            accepted.append(c)
        news.append(len(accepted))
        room = capacity - len(stored)
        stored += accepted[:room]
        overflow += max(0, len(accepted) - room)
    return np.array(stored).reshape(-1, 3), overflow, news


@pytest.mark.parametrize("capacity", [400, 60])
def test_matches_numpy_reference_on_random_streams(capacity):
    rng = np.random.default_rng(capacity)
    min_dist = 0.005
    steps = []
    for _ in range(12):
        # Clustered candidates a few mm apart, so both rules (vs buffer, within step) matter.
        centre = rng.uniform(-0.03, 0.03, 3) + [0.7, 0.0, 0.05]
        cand = centre + rng.normal(scale=0.006, size=(32, 3))
        steps.append((cand.astype(np.float32), rng.random(32) < 0.8))
    ref_points, ref_overflow, ref_news = _reference_stream(steps, capacity, min_dist)

    insert = jax.jit(lambda b, c, m: insert_points(b, c, m, min_dist, chunk=64))
    buf = make_point_buffer(capacity)
    news = []
    for cand, mask in steps:
        buf, n = insert(buf, jnp.asarray(cand), jnp.asarray(mask))
        news.append(int(n))
    assert news == ref_news
    assert int(buf.count) == len(ref_points)
    assert int(buf.overflow) == ref_overflow
    np.testing.assert_allclose(np.asarray(buf.points)[: len(ref_points)], ref_points, atol=1e-7)
    assert not np.asarray(buf.points)[len(ref_points) :].any()
    if capacity == 60:
        assert ref_overflow > 0  # the case really exercises overflow


def test_bad_shapes_and_capacity():
    with pytest.raises(ValueError, match="capacity"):
        make_point_buffer(0)
    buf = make_point_buffer(8)
    with pytest.raises(ValueError, match=r"\[K, 3\]"):
        insert_points(buf, jnp.zeros((4, 2)), jnp.ones(4, bool))
    with pytest.raises(ValueError, match="mask"):
        insert_points(buf, jnp.zeros((4, 3)), jnp.ones(3, bool))
