"""Perception: partial views, encoder, diffusion, clustering, identification (CPU, tiny models)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import trimesh
from scipy.sparse.csgraph import connected_components as scipy_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tactful_jax import perception as pc
from tactful_jax.geometry import chamfer_distance, quat_rotate
from tactful_jax.sim.objects import HELD_OUT_OBJECTS, OBJECT_NAMES, PAPER_OBJECTS, build_object, load_object

TINY = pc.NetworkConfig(encoder_widths=(16, 32), denoiser_width=64, denoiser_blocks=2, time_features=16)


@pytest.fixture(scope="module")
def bank():
    return pc.make_object_bank(PAPER_OBJECTS)


# ----------------------------------------------------------------------------- data
def test_poisson_disk_subset_respects_spacing():
    pts = np.random.default_rng(0).uniform(size=(800, 3)) * 0.1
    sub = pc.poisson_disk_subset(pts, 0.01)
    d, _ = cKDTree(sub).query(sub, k=2)
    assert d[:, 1].min() >= 0.01
    # maximal: every dropped point is within the radius of a kept one
    assert cKDTree(sub).query(pts)[0].max() < 0.01


def test_partial_views_lie_on_the_posed_surface_with_requested_coverage(bank):
    cfg = pc.ViewConfig(noise_m=0.0, coverage=(0.2, 0.5))
    views = jax.jit(lambda k: pc.sample_views(k, bank, cfg, 12))(jax.random.PRNGKey(3))
    for b in range(12):
        name = PAPER_OBJECTS[int(views.object_index[b])]
        mesh, _ = build_object(name)
        q = np.asarray(views.quat[b])
        r = Rotation.from_quat([q[1], q[2], q[3], q[0]])
        local_pts = r.inv().apply(np.asarray(views.points[b][views.mask[b]]) - np.asarray(views.position[b]))
        _, dist, _ = trimesh.proximity.closest_point(mesh, local_pts)
        assert dist.max() < 1e-4  # noiseless views are surface points at the pose
        local_gt = r.inv().apply(np.asarray(views.gt[b]) - np.asarray(views.position[b]))
        assert trimesh.proximity.closest_point(mesh, local_gt)[1].max() < 1e-4
        thinned = int(bank.thinned_mask[views.object_index[b]].sum())
        cov = float(views.coverage[b])
        assert 0.2 - 1 / thinned <= cov <= 0.5 + 1 / thinned
        assert int(views.mask[b].sum()) == min(round(cov * thinned), cfg.partial_points)
    assert np.all(np.asarray(views.points)[~np.asarray(views.mask)] == 0.0)


def test_log_uniform_coverage_matches_scipy_loguniform():
    from scipy import stats

    lo, hi = 0.02, 0.5
    keys = jax.random.split(jax.random.PRNGKey(5), 4000)
    draw = lambda cfg: np.asarray(jax.vmap(lambda k: pc.sample_coverage(k, cfg))(keys))  # noqa: E731
    log = draw(pc.ViewConfig(coverage=(lo, hi), coverage_log_uniform=True))
    flat = draw(pc.ViewConfig(coverage=(lo, hi)))
    assert lo <= log.min() and log.max() <= hi
    assert stats.kstest(log, stats.loguniform(lo, hi).cdf).pvalue > 0.01
    assert stats.kstest(flat, stats.loguniform(lo, hi).cdf).pvalue < 1e-6  # the test tells them apart
    assert stats.kstest(flat, stats.uniform(lo, hi - lo).cdf).pvalue > 0.01


def test_view_config_rejects_bad_ranges():
    with pytest.raises(ValueError, match="coverage"):
        pc.ViewConfig(coverage=(0.6, 0.3))
    with pytest.raises(ValueError, match="unknown object"):
        pc.make_object_bank(["cube", "teapot"])


# ----------------------------------------------------------------------------- networks
def test_encoder_is_permutation_invariant_masked_and_deterministic():
    model = pc.CompletionModel(TINY)
    key = jax.random.PRNGKey(0)
    x = jax.random.normal(key, (64, 3))
    mask = jnp.arange(64) < 40
    params = model.init(key, x[None], mask[None], jnp.zeros((1, 32, 3)), jnp.zeros(1))
    enc = jax.jit(lambda x, m: model.apply(params, x, m, method=pc.CompletionModel.encode))
    f = enc(x, mask)
    assert f.shape == (1084,)
    perm = jax.random.permutation(jax.random.PRNGKey(1), 64)
    np.testing.assert_allclose(enc(x[perm], mask[perm]), f, atol=1e-5)
    garbage = jnp.where(mask[:, None], x, 1e3)  # masked points must not matter
    np.testing.assert_allclose(enc(garbage, mask), f, atol=1e-5)
    np.testing.assert_array_equal(enc(x, mask), f)
    assert np.all(np.isfinite(enc(x, jnp.zeros(64, bool))))


def test_embed_is_c_t_sized_and_locates_the_cloud():
    cfg = pc.PerceptionConfig(network=TINY)
    params = pc.init_state(cfg).params
    pts = jax.random.normal(jax.random.PRNGKey(0), (128, 3)) * 0.02 + jnp.array([0.7, 0.1, 0.05])
    mask = jnp.arange(128) < 100
    lo, hi = jnp.array([0.3, -0.3, 0.0]), jnp.array([0.9, 0.3, 0.5])
    c = pc.embed(cfg.network, params, pts, mask, lo, hi)
    assert c.shape == (pc.EMBED_SIZE,)
    centre = np.asarray(pts[:100]).mean(0)
    np.testing.assert_allclose(c[1084:1087], 2 * (centre - lo) / (hi - lo) - 1, atol=1e-5)
    np.testing.assert_allclose(c[1087], 100 / 128, rtol=1e-6)
    # Translating the cloud changes only the location part: the encoder sees the normalised cloud.
    c2 = pc.embed(cfg.network, params, pts + jnp.array([0.05, 0.0, 0.0]), mask, lo, hi)
    np.testing.assert_allclose(c2[:1084], c[:1084], atol=1e-4)


def test_cosine_schedule_ends():
    a0, s0 = pc.alpha_sigma(jnp.array(0.0))
    a1, s1 = pc.alpha_sigma(jnp.array(1.0))
    assert float(a0) == pytest.approx(1.0) and float(s0) == pytest.approx(0.0, abs=1e-3)
    assert float(a1) == pytest.approx(0.0, abs=1e-6) and float(s1) == pytest.approx(1.0)
    t = jnp.linspace(0, 1, 11)
    a, s = pc.alpha_sigma(t)
    np.testing.assert_allclose(a**2 + s**2, 1.0, atol=1e-6)
    assert np.all(np.diff(np.asarray(a)) < 0)


def test_diffusion_overfits_one_view_and_its_completion_lands_near_the_truth(bank):
    """Tiny model, one fixed (partial, truth) pair: the loss falls and a sample lands on the truth."""
    cfg = dataclasses.replace(pc.PerceptionConfig(network=TINY), views=pc.ViewConfig(gt_points=128))
    view = pc.sample_view(jax.random.PRNGKey(5), bank, cfg.views, 0)
    x, centre = pc.normalise(view.points[None], view.mask[None], TINY.scale_m)
    target = (view.gt[None] - centre[:, None]) / TINY.scale_m
    batch = 16
    xb, mb, tb = (jnp.repeat(a, batch, 0) for a in (x, view.mask[None], target))
    model = pc.CompletionModel(TINY)
    params = model.init(jax.random.PRNGKey(0), xb, mb, tb, jnp.zeros(batch))
    opt = optax.adam(3e-3)

    @jax.jit
    def train(params, opt_state, key):
        def one(carry, k):
            p, o = carry
            loss, g = jax.value_and_grad(lambda p: pc.diffusion_loss(model, p, k, xb, mb, tb))(p)
            u, o = opt.update(g, o, p)
            return (optax.apply_updates(p, u), o), loss

        (params, opt_state), losses = jax.lax.scan(one, (params, opt_state), jax.random.split(key, 400))
        return params, opt_state, losses

    params, _, losses = train(params, opt.init(params), jax.random.PRNGKey(1))
    first, last = float(jnp.mean(losses[:20])), float(jnp.mean(losses[-50:]))
    assert last < 0.6 * first, (first, last)
    done = pc.complete(TINY, params, jax.random.PRNGKey(2), view.points, view.mask, 128, steps=16)
    assert done.shape == (128, 3)
    cd = float(chamfer_distance(done, view.gt).total)
    raw = float(chamfer_distance(view.points, view.gt, view.mask).total)
    # The floor: two independent 128-point samples of the true surface are this far apart.
    other = load_object(PAPER_OBJECTS[0]).surface_points[np.random.default_rng(9).choice(4096, 128, replace=False)]
    floor = float(chamfer_distance(quat_rotate(view.quat[None], jnp.asarray(other)) + view.position, view.gt).total)
    assert cd < 1.6 * floor and cd < 0.6 * raw, (cd, floor, raw)
    # Deterministic for a key; world frame follows the cloud.
    again = pc.complete(TINY, params, jax.random.PRNGKey(2), view.points, view.mask, 128, steps=16)
    np.testing.assert_array_equal(done, again)
    shift = jnp.array([0.1, -0.05, 0.02])
    moved = pc.complete(TINY, params, jax.random.PRNGKey(2), view.points + shift, view.mask, 128, steps=16)
    np.testing.assert_allclose(moved, done + shift, atol=1e-4)


def test_train_step_runs_and_updates(bank):
    cfg = pc.PerceptionConfig(network=TINY, batch_size=4, steps=10, warmup_steps=2,
                              views=pc.ViewConfig(partial_points=64, gt_points=64))  # fmt: skip
    state = pc.init_state(cfg)
    step = pc.make_train_step(cfg, bank)
    new, loss = step(state, 3)
    assert int(new.step) == 3 and np.isfinite(float(loss))
    a, b = jax.tree.leaves(state.params)[0], jax.tree.leaves(new.params)[0]
    assert not np.allclose(a, b)
    # Same state, same steps: bit-identical (resume determinism).
    again, loss2 = step(state, 3)
    for x, y in zip(jax.tree.leaves(new), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(x, y)


def test_init_from_starts_at_the_named_weights_and_refuses_another_network():
    from tactful_jax.checkpoints import CheckpointError
    from tactful_jax.perception.pretrained import load_pretrained

    source, weights = load_pretrained("smoke")
    cfg = dataclasses.replace(source, init_from="smoke", steps=5, learning_rate=1e-4)
    state = pc.init_state(cfg, params=pc.initial_params(cfg))
    assert int(state.step) == 0
    for a, b, c in zip(jax.tree.leaves(weights), jax.tree.leaves(state.params), jax.tree.leaves(state.ema_params),
                       strict=True):  # fmt: skip
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert pc.initial_params(dataclasses.replace(cfg, init_from="")) is None
    with pytest.raises(ValueError, match="network"):
        pc.initial_params(dataclasses.replace(cfg, network=TINY))
    with pytest.raises(ValueError, match="partial_points"):
        pc.initial_params(dataclasses.replace(cfg, views=dataclasses.replace(cfg.views, partial_points=7)))
    with pytest.raises(CheckpointError, match="no config.json"):
        pc.initial_params(dataclasses.replace(cfg, init_from="/nonexistent/weights"))


# ----------------------------------------------------------------------------- clustering
def test_clusters_match_scipy_components_and_separate_objects_in_a_bin():
    rng = np.random.default_rng(0)
    centres = np.array([[0.45, -0.15, 0.04], [0.75, 0.12, 0.05], [0.55, 0.15, 0.03]])
    pts, owner = [], []
    for i, (name, c) in enumerate(zip(("cube", "torus", "bottle"), centres, strict=True)):
        s = load_object(name).surface_points
        s = s[rng.choice(len(s), [150, 60, 100][i], replace=False)]
        pts.append(s + c)
        owner += [i] * len(s)
    pts = np.concatenate(pts).astype(np.float32)
    owner = np.array(owner)
    n = 400
    padded = np.zeros((n, 3), np.float32)
    padded[: len(pts)] = pts
    mask = np.arange(n) < len(pts)
    cl = jax.jit(lambda p, m: pc.cluster_points(p, m, radius_m=0.03, max_clusters=4))(padded, mask)
    assert int(cl.count) == 3 and int(cl.dropped) == 0
    np.testing.assert_array_equal(np.asarray(cl.sizes), [150, 100, 60, 0])
    labels = np.asarray(cl.labels)
    assert np.all(labels[len(pts) :] == -1)
    for i, expected_rank in enumerate([0, 2, 1]):
        assert np.all(labels[: len(pts)][owner == i] == expected_rank)
    # Against SciPy on a random cloud at a radius where components are non-trivial.
    x = rng.uniform(size=(300, 3)).astype(np.float32)
    m = rng.uniform(size=300) < 0.9
    comp = np.asarray(pc.connected_components(jnp.asarray(x), jnp.asarray(m), 0.08))
    idx = np.flatnonzero(m)
    adj = cKDTree(x[idx]).sparse_distance_matrix(cKDTree(x[idx]), 0.08).tocsr()
    adj.data[:] = 1
    adj.setdiag(1)
    k, ref = scipy_components(adj, directed=False)
    ours = comp[idx]
    assert len(np.unique(ours)) == k
    for c in range(k):  # the same partition
        assert len(np.unique(ours[ref == c])) == 1
    assert np.all(comp[~m] == 300)


def test_clusters_beyond_capacity_are_counted():
    pts = jnp.asarray(np.arange(6)[:, None] * np.array([[1.0, 0, 0]]), jnp.float32)
    cl = pc.cluster_points(pts, jnp.ones(6, bool), radius_m=0.1, max_clusters=4)
    assert int(cl.count) == 6 and int(cl.dropped) == 2
    assert int(jnp.sum(cl.labels >= 0)) == 4


# ----------------------------------------------------------------------------- identification
def test_kabsch_matches_scipy():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    r_true = Rotation.random(random_state=1)
    dst = r_true.apply(src) + np.array([0.1, -0.2, 0.3])
    r, t = pc.kabsch(jnp.asarray(src, jnp.float32), jnp.asarray(dst, jnp.float32), jnp.ones(50))
    np.testing.assert_allclose(np.asarray(r), r_true.as_matrix(), atol=1e-4)
    np.testing.assert_allclose(np.asarray(t), [0.1, -0.2, 0.3], atol=1e-4)
    assert len(pc.initial_rotations(2)) == 48
    dets = np.linalg.det(pc.initial_rotations(2))
    np.testing.assert_allclose(dets, 1.0, atol=1e-5)


@pytest.fixture(scope="module")
def library():
    return pc.make_library(OBJECT_NAMES, model_points=128)


def _posed_cloud(name, seed, n=256):
    rng = np.random.default_rng(seed)
    s = load_object(name).surface_points
    pts = s[rng.choice(len(s), n, replace=False)]  # a different sample from the library's model points
    r = Rotation.random(random_state=seed)
    return r.apply(pts) + rng.uniform([0.4, -0.2, 0.0], [0.8, 0.2, 0.1])


def test_identification_picks_the_right_object_at_random_poses(library):
    cfg = pc.IdentifyConfig(model_points=128)
    ident = jax.jit(lambda c: pc.identify(library, c, jnp.ones(c.shape[0], bool), cfg))
    for i, name in enumerate(OBJECT_NAMES):
        cloud = jnp.asarray(_posed_cloud(name, 10 + i), jnp.float32)
        res = ident(cloud)
        assert int(res.best) == i, (name, np.asarray(res.scores))
        assert float(res.confidence[i]) > 0.5, (name, np.asarray(res.confidence))
        # The aligned model really lies on the cloud.
        assert float(res.scores[i]) < 0.0


def test_identification_reports_low_confidence_for_a_shape_not_in_the_library():
    lib = pc.make_library(PAPER_OBJECTS, model_points=128)
    cfg = pc.IdentifyConfig(model_points=128)
    ident = jax.jit(lambda c: pc.identify(lib, c, jnp.ones(c.shape[0], bool), cfg))
    for j, name in enumerate(HELD_OUT_OBJECTS):
        res = ident(jnp.asarray(_posed_cloud(name, 40 + j), jnp.float32))
        assert float(jnp.max(res.confidence)) < 0.5, (name, np.asarray(res.scores), np.asarray(res.confidence))
        assert float(res.none_confidence) > 0.5
    empty = pc.identify(lib, jnp.zeros((8, 3)), jnp.zeros(8, bool), cfg)
    assert np.all(np.isinf(np.asarray(empty.scores))) and float(empty.none_confidence) == pytest.approx(1.0)


def test_identify_rejects_bad_shapes_and_modes(library):
    with pytest.raises(ValueError, match="cloud"):
        pc.identify(library, jnp.zeros((8, 2)), jnp.ones(8, bool))
    with pytest.raises(ValueError, match="mode"):
        pc.IdentifyConfig(mode="fuzzy")


def test_quat_convention_of_views_matches_geometry():
    q = pc.random_quat(jax.random.PRNGKey(0))
    v = jnp.array([[1.0, 2.0, 3.0]])
    r = Rotation.from_quat([q[1], q[2], q[3], q[0]])
    np.testing.assert_allclose(quat_rotate(q[None], v)[0], r.apply(np.asarray(v))[0], atol=1e-5)
