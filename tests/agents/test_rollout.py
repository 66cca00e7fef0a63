"""`run_episodes` in chunks (one compiled scan of several steps) against stepping one at a time."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.agents.rollout import chunk_steps, run_episodes
from tactful_jax.cli.config import load_config
from tactful_jax.envs import BinSearchEnv


def test_chunked_episodes_equal_stepping_one_at_a_time_and_stop_where_the_last_ends():
    """A horizon of 6 steps ends every episode inside the 8-step chunk: the results, the Chamfer
    curve (6 steps, not 8) and the demonstrations equal those of stepping one at a time."""
    env = BinSearchEnv(load_config("smoke", {"horizon": 6}))
    policy = lambda s, obs, key: (jnp.zeros(12).at[2].set(-1.0).at[0].set(0.3).at[6:].set(0.5), s)  # noqa: E731
    key = jax.random.PRNGKey(4)
    assert chunk_steps(8, 50) == 8
    got = {size: run_episodes(env, policy, jnp.zeros(()), 2, 8, key, record=True, chunk=size) for size in (50, 1)}
    (res, demos), (want, want_demos) = got[50], got[1]
    np.testing.assert_array_equal(np.asarray(res.steps), [6, 6])
    np.testing.assert_array_equal(np.asarray(res.steps), np.asarray(want.steps))
    assert res.chamfer_curve.shape == want.chamfer_curve.shape == (2, 6)
    np.testing.assert_allclose(res.chamfer_curve, want.chamfer_curve, rtol=1e-5, equal_nan=True)
    for name in ("success", "failure", "chamfer_m", "init_distance_m", "target", "timeout"):
        np.testing.assert_allclose(np.asarray(getattr(res, name)), np.asarray(getattr(want, name)), rtol=1e-5,
                                   err_msg=name)  # fmt: skip
    assert len(demos.obs) == len(want_demos.obs) == 12
    np.testing.assert_allclose(demos.obs, want_demos.obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(demos.action, want_demos.action)
    np.testing.assert_array_equal(demos.t, want_demos.t)
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        run_episodes(env, policy, jnp.zeros(()), 2, 8, key, chunk=0)
