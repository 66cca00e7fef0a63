"""The env wired to the shipped perception: learned c_t, completed reconstruction."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.agents import make_env
from tactful_jax.checkpoints import CheckpointError
from tactful_jax.cli.config import load_config
from tactful_jax.envs import OBS_SIZE, OBS_SIZES, BinSearchEnv
from tactful_jax.geometry import insert_points, make_point_buffer
from tactful_jax.perception import embed
from tactful_jax.perception.pretrained import PRETRAINED_DIR, available, load_pretrained, manifest


@pytest.fixture(scope="module")
def env():
    return make_env(load_config("smoke", {"shape_completion": True, "completion_min_points": 8}), perception="smoke")


def test_shipped_weights_load_with_their_provenance():
    assert {"default", "smoke"} <= set(available())
    for name in ("default", "smoke"):
        config, params = load_pretrained(name)
        made = manifest(PRETRAINED_DIR / name)
        assert made["steps"] > 0 and "perception-train" in " ".join(made["trained_by"]["commands"])
        assert len(made["commit"]) == 40
        leaves = jax.tree.leaves(params)
        assert leaves and all(np.isfinite(np.asarray(x)).all() for x in leaves)
    with pytest.raises(CheckpointError, match="no shipped perception weights"):
        load_pretrained("nonexistent")


def _buffer(env, n):
    rng = np.random.default_rng(0)
    cand = jnp.asarray(rng.uniform([0.5, -0.1, 0.0], [0.6, 0.0, 0.05], size=(n, 3)), jnp.float32)
    return insert_points(make_point_buffer(env.config.point_capacity), cand, jnp.ones(n, bool), 0.005)[0]


def test_c_t_is_the_frozen_encoder_of_the_cloud(env):
    ts = jax.jit(env.reset)(jax.random.PRNGKey(0)).pipeline_state.replace(points=_buffer(env, 64))
    obs = jax.jit(env._observation)(ts, jnp.zeros(1062))
    assert obs.shape == (OBS_SIZE,)
    c0 = sum(v for k, v in OBS_SIZES.items() if k != "c")
    c = obs[c0 : c0 + 1088]
    config, params = load_pretrained("smoke")
    want = embed(config.network, params, ts.points.points, ts.points.mask, env.workspace_lower, env.workspace_upper)
    np.testing.assert_allclose(c, want, atol=1e-5)
    assert not np.allclose(c, env._placeholder_embedding(ts.points), atol=1e-2)  # not the placeholder


def test_reconstruction_uses_the_completion_once_there_are_enough_points(env):
    few, many = _buffer(env, 3), _buffer(env, 64)
    key = jax.random.PRNGKey(1)
    pts, mask = env.reconstruction(few, key)
    assert int(mask.sum()) == 3  # raw cloud below completion_min_points
    np.testing.assert_array_equal(pts[:3], few.points[:3])
    pts, mask = env.reconstruction(many, key)
    dense = env.completer(key, many.points, many.mask)
    assert int(mask.sum()) == dense.shape[0]
    np.testing.assert_allclose(pts[: dense.shape[0]], dense, atol=1e-6)


def test_shape_completion_without_a_completer_is_an_error():
    with pytest.raises(ValueError, match="completer"):
        BinSearchEnv(load_config("smoke", {"shape_completion": True}))
    with pytest.raises(ValueError, match="completer"):
        make_env(load_config("smoke", {"shape_completion": True}), perception=None)
