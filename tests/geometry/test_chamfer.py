import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from tactful_jax.geometry import chamfer_distance, naive_chamfer_distance, nearest_distance


def _reference(p, q):
    """SciPy cKDTree Chamfer-L2 (paper's definition) of two non-empty clouds."""
    d_pq, _ = cKDTree(q).query(p)
    d_qp, _ = cKDTree(p).query(q)
    return d_pq.mean() + d_qp.mean(), d_pq.mean(), d_qp.mean()


@pytest.mark.parametrize("n,m,chunk", [(7, 300, 64), (500, 129, 64), (1000, 1000, 256), (33, 33, 8), (300, 200, None)])
def test_matches_ckdtree_with_masks(n, m, chunk):
    rng = np.random.default_rng(n * 1000 + m)
    # Clouds far from the origin, as in the bin (float32 conditioning matters there).
    p = rng.normal(size=(n, 3)) * 0.05 + [0.7, 0.1, 0.05]
    q = rng.normal(size=(m, 3)) * 0.05 + [0.71, 0.1, 0.06]
    pm, qm = rng.random(n) < 0.7, rng.random(m) < 0.6
    pm[0] = qm[0] = True
    total, a, b = _reference(p[pm], q[qm])
    res = jax.jit(lambda *x: chamfer_distance(*x, chunk=chunk))(
        jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32), jnp.asarray(pm), jnp.asarray(qm)
    )
    np.testing.assert_allclose([res.total, res.p_to_q, res.q_to_p], [total, a, b], rtol=1e-4, atol=2e-6)


def test_prefix_count_skips_empty_tiles_batched():
    """With q_count (valid points only in the first rows, as in a point buffer), the search over
    the prefix's tiles equals cKDTree per scene, under vmap with a different count in each (0:
    inf; one inside the first tile; one ending mid-tile; the whole capacity)."""
    rng = np.random.default_rng(7)
    cap, chunk = 300, 64
    counts = np.array([0, 5, 141, cap])
    q = rng.normal(size=(len(counts), cap, 3)) * 0.05 + [0.7, 0.1, 0.05]
    qm = (np.arange(cap)[None] < counts[:, None]) & (rng.random((len(counts), cap)) < 0.8)
    qm[1:, 0] = True
    p = rng.normal(size=(len(counts), 90, 3)) * 0.05 + [0.7, 0.1, 0.05]
    fn = jax.jit(jax.vmap(lambda p, q, m, c: nearest_distance(p, q, m, chunk, q_count=c)))
    got = np.asarray(fn(*(jnp.asarray(x, jnp.float32) for x in (p, q)), jnp.asarray(qm), jnp.asarray(counts)))
    assert np.isinf(got[0]).all()
    for i in range(1, len(counts)):
        np.testing.assert_allclose(got[i], cKDTree(q[i][qm[i]]).query(p[i])[0], rtol=1e-4, atol=2e-6)
    # A count that hides valid rows changes the answer: the prefix is a promise the caller keeps.
    short = np.asarray(fn(*(jnp.asarray(x, jnp.float32) for x in (p, q)), jnp.asarray(qm), jnp.asarray([0, 5, 64, 64])))
    assert (short[3] >= got[3] - 1e-7).all() and (short[3] > got[3] + 1e-6).any()


def _while_loops(jaxpr):
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "while":
            yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from _while_loops(sub)


def test_prefix_loop_stays_scalar_under_nested_vmap():
    """Under vmap (two levels, as in the task's scoring) the prefix search runs one loop whose trip
    count is the batch's largest count: its condition is a scalar, its body has no per-scene select
    or gather (a batched trip count brings both), and the answer still equals cKDTree's."""
    rng = np.random.default_rng(3)
    cap, chunk = 200, 32
    counts = np.array([[3, 70], [0, 150]])
    q = rng.normal(size=(2, 2, cap, 3)) * 0.05
    qm = np.arange(cap) < counts[..., None]
    p = rng.normal(size=(2, 2, 40, 3)) * 0.05
    fn = jax.vmap(jax.vmap(lambda p, q, m, c: nearest_distance(p, q, m, chunk, q_count=c)))
    args = (jnp.asarray(p, jnp.float32), jnp.asarray(q, jnp.float32), jnp.asarray(qm), jnp.asarray(counts))
    loops = list(_while_loops(jax.make_jaxpr(fn)(*args).jaxpr))
    assert loops, "no while loop: the prefix search is gone"
    for eqn in loops:
        assert eqn.params["cond_jaxpr"].out_avals[0].shape == ()
        body = {e.primitive.name for e in eqn.params["body_jaxpr"].jaxpr.eqns}
        assert not body & {"select_n", "gather"}, body
    got = np.asarray(jax.jit(fn)(*args))
    for i, j in np.ndindex(2, 2):
        if counts[i, j] == 0:
            assert np.isinf(got[i, j]).all()
        else:
            want = cKDTree(q[i, j, : counts[i, j]]).query(p[i, j])[0]
            np.testing.assert_allclose(got[i, j], want, rtol=1e-4, atol=2e-6)


def test_symmetric_zero_for_identical_and_naive_agrees():
    rng = np.random.default_rng(1)
    p = jnp.asarray(rng.random((200, 3)), jnp.float32)
    q = jnp.asarray(rng.random((150, 3)), jnp.float32)
    pq, qp = chamfer_distance(p, q, chunk=32), chamfer_distance(q, p, chunk=32)
    np.testing.assert_allclose(pq.total, qp.total, rtol=1e-6)
    np.testing.assert_allclose(pq.p_to_q, qp.q_to_p, rtol=1e-6)
    assert float(chamfer_distance(p, p).total) < 1e-6
    np.testing.assert_allclose(naive_chamfer_distance(p, q).total, pq.total, rtol=1e-6)


def test_empty_masks_documented_and_never_nan():
    p = jnp.ones((5, 3))
    q = jnp.zeros((4, 3))
    none_p, none_q = jnp.zeros(5, bool), jnp.zeros(4, bool)
    both_empty = chamfer_distance(p, q, none_p, none_q)
    assert float(both_empty.total) == 0.0
    one_empty = chamfer_distance(p, q, None, none_q)
    assert float(one_empty.p_to_q) == np.inf and float(one_empty.q_to_p) == 0.0
    finite = chamfer_distance(p, q, None, none_q, empty_value=0.5)
    assert float(finite.total) == 0.5
    for r in (both_empty, one_empty, finite):
        assert not np.isnan(np.asarray([r.total, r.p_to_q, r.q_to_p])).any()


def test_batched_and_no_retrace():
    traces = []

    def f(p, q, pm, qm):
        traces.append(1)
        return chamfer_distance(p, q, pm, qm, chunk=16).total

    g = jax.jit(jax.vmap(f))
    rng = np.random.default_rng(2)
    for _ in range(3):
        p = rng.random((4, 40, 3)).astype(np.float32)
        q = rng.random((4, 50, 3)).astype(np.float32)
        pm, qm = rng.random((4, 40)) < 0.5, rng.random((4, 50)) < 0.5
        pm[:, 0] = qm[:, 0] = True
        out = np.asarray(g(p, q, pm, qm))
        for b in range(4):
            np.testing.assert_allclose(out[b], _reference(p[b][pm[b]], q[b][qm[b]])[0], rtol=1e-4)
    assert len(traces) == 1


def test_nearest_distance_bad_shapes():
    with pytest.raises(ValueError, match=r"\[M, 3\]|\[N, 3\]"):
        nearest_distance(jnp.zeros((3, 2)), jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="q_mask"):
        nearest_distance(jnp.zeros((3, 3)), jnp.zeros((4, 3)), jnp.ones(5, bool))
    with pytest.raises(ValueError, match="chunk must be >= 1 or None"):
        nearest_distance(jnp.zeros((3, 3)), jnp.zeros((4, 3)), chunk=0)
