"""`run_episodes` in chunks (one compiled scan of several steps) against stepping one at a time."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.agents.rollout import chunk_sizes, run_episodes
from tactful_jax.cli.config import load_config
from tactful_jax.envs import BinSearchEnv


def test_chunk_sizes_split_the_steps_in_one_compile_where_a_divisor_is_long_enough():
    assert chunk_sizes(2000, 50) == [50] * 40
    assert chunk_sizes(12, 50) == [12] and chunk_sizes(37, 50) == [37] and chunk_sizes(1, 50) == [1]
    assert chunk_sizes(60, 50) == [30, 30] and chunk_sizes(12, 5) == [4, 4, 4]
    # no divisor at least half a chunk long: full chunks and a shorter last one (a second compile)
    assert chunk_sizes(1999, 50) == [50] * 39 + [49]
    assert chunk_sizes(7, 5) == [5, 2] and chunk_sizes(7, 1) == [1] * 7 and chunk_sizes(0, 50) == []
    for steps in range(0, 130):
        for chunk in (1, 2, 5, 16, 50):
            sizes = chunk_sizes(steps, chunk)
            assert sum(sizes) == steps and all(1 <= n <= chunk for n in sizes) and len(set(sizes)) <= 2
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        chunk_sizes(10, 0)
    with pytest.raises(ValueError, match="steps must be >= 0"):
        chunk_sizes(-1, 5)


def test_chunked_episodes_equal_stepping_one_at_a_time_and_stop_where_the_last_ends():
    """7 steps in chunks of 5 and 2; a horizon of 6 steps ends every episode inside the second
    chunk: the results, the Chamfer curve (6 steps, not 7) and the demonstrations equal those of
    stepping one at a time."""
    env = BinSearchEnv(load_config("smoke", {"horizon": 6}))
    policy = lambda s, obs, key: (jnp.zeros(12).at[2].set(-1.0).at[0].set(0.3).at[6:].set(0.5), s)  # noqa: E731
    key = jax.random.PRNGKey(4)
    assert chunk_sizes(7, 5) == [5, 2]
    done = {5: [], 1: []}  # on_progress: steps done after each, up to the last episode's end
    got = {size: run_episodes(env, policy, jnp.zeros(()), 2, 7, key, record=True, chunk=size,
                              on_progress=done[size].append) for size in (5, 1)}  # fmt: skip
    assert done[5] == done[1] == [1, 2, 3, 4, 5, 6]
    (res, demos), (want, want_demos) = got[5], got[1]
    np.testing.assert_array_equal(np.asarray(res.steps), [6, 6])
    np.testing.assert_array_equal(np.asarray(res.steps), np.asarray(want.steps))
    assert res.chamfer_curve.shape == want.chamfer_curve.shape == (2, 6)
    np.testing.assert_allclose(res.chamfer_curve, want.chamfer_curve, rtol=1e-5, equal_nan=True)
    for name in ("success", "failure", "chamfer_m", "init_distance_m", "target", "timeout"):
        np.testing.assert_allclose(np.asarray(getattr(res, name)), np.asarray(getattr(want, name)), rtol=1e-5,
                                   err_msg=name)  # fmt: skip
    # how far each target moved (against the states themselves: tests/sharding, whose rollout has on_step)
    np.testing.assert_allclose(res.target_moved_m, want.target_moved_m, rtol=1e-4, atol=1e-7)
    assert len(demos.obs) == len(want_demos.obs) == 12
    np.testing.assert_allclose(demos.obs, want_demos.obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(demos.action, want_demos.action)
    np.testing.assert_array_equal(demos.t, want_demos.t)
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        run_episodes(env, policy, jnp.zeros(()), 2, 8, key, chunk=0)
