"""DAgger's mixture rollout and its dataset: the expert labels every step, the driver's action is taken."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.agents import dagger
from tactful_jax.agents.rollout import Demos, run_episodes
from tactful_jax.cli.config import load_config
from tactful_jax.envs import BinSearchEnv


def _expert(s, obs, key):  # memory: its step count; the x command alternates with it (a hand-known label)
    return jnp.zeros(12).at[2].set(-1.0).at[0].set(jnp.where(s % 2 == 0, 0.3, -0.3)).at[6:].set(0.2), s + 1


def _learner(s, obs, key):
    return jnp.zeros(12).at[1].set(0.5).at[6:].set(-0.4), s


def test_the_mixture_takes_the_drivers_action_and_records_the_experts_in_every_scene():
    """Two scenes, the expert driving scene 0 and the learner scene 1, against the expert alone on the
    same scenes: scene 0 is the expert's own episode (observations and actions); in scene 1 the learner's
    actions were taken (`on_step`) and moved the hand elsewhere, while the recorded actions are the
    expert's, its memory advancing there too (the alternating command, by hand)."""
    env = BinSearchEnv(load_config("smoke", {"horizon": 6}))
    key = jax.random.PRNGKey(4)
    _, alone = run_episodes(env, _expert, jnp.zeros((), jnp.int32), 2, 6, key, record=True)
    start = dagger.init_mixture(jnp.zeros((), jnp.int32), 2, 12, 0.5, jax.random.PRNGKey(0))
    start = start._replace(drive=jnp.array([True, False]))
    taken = []
    _, mixed = run_episodes(env, dagger.mixture(_learner, _expert), start, 2, 6, key, record=True,
                            label=dagger.label, batched_state=True,
                            on_step=lambda t, state, ps, action, done: taken.append(np.asarray(action)))  # fmt: skip
    assert len(mixed.t) == len(alone.t) == 12
    s0, s1 = mixed.episode == 0, mixed.episode == 1
    np.testing.assert_allclose(mixed.obs[s0], alone.obs[alone.episode == 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(mixed.action[s0], alone.action[alone.episode == 0])
    want = np.stack([np.asarray(_expert(t, None, None)[0]) for t in range(6)])
    np.testing.assert_array_equal(mixed.action[s1], want)
    np.testing.assert_array_equal(mixed.t[s1], np.arange(6))
    taken = np.stack(taken)  # [T, B, A]
    np.testing.assert_array_equal(taken[:, 0], want)
    np.testing.assert_array_equal(taken[:, 1], np.broadcast_to(np.asarray(_learner(0, None, None)[0]), (6, 12)))
    p = slice(0, 3)  # the end-effector position, newest observation: the learner's scene went elsewhere
    assert np.abs(mixed.obs[s1][-1, p] - alone.obs[alone.episode == 1][-1, p]).max() > 1e-3
    with pytest.raises(ValueError, match="leading axis of 3 scenes"):
        run_episodes(env, dagger.mixture(_learner, _expert), start, 3, 6, key, batched_state=True)


def test_the_mixture_draws_the_driving_scenes_with_beta_and_rounds_decay():
    s = dagger.init_mixture({"m": jnp.zeros(2)}, 4000, 3, 0.3, jax.random.PRNGKey(1))
    assert s.expert["m"].shape == (4000, 2) and s.label.shape == (4000, 3)
    assert abs(float(s.drive.mean()) - 0.3) < 0.03
    assert not dagger.init_mixture(0.0, 50, 3, 0.0, jax.random.PRNGKey(1)).drive.any()
    assert dagger.init_mixture(0.0, 50, 3, 1.0, jax.random.PRNGKey(1)).drive.all()
    assert [dagger.round_beta(0.5, r) for r in (1, 2, 3)] == [0.5, 0.25, 0.125]
    with pytest.raises(ValueError, match="beta"):
        dagger.init_mixture(0.0, 4, 3, 1.5, jax.random.PRNGKey(1))
    with pytest.raises(ValueError, match="count from 1"):
        dagger.round_beta(0.5, 0)


def _demos(rng, episodes, lengths, k=3):
    ep = np.concatenate([np.full(n, e) for e, n in zip(episodes, lengths, strict=True)])
    t = np.concatenate([np.arange(n) for n in lengths])
    n = len(t)
    return Demos(rng.normal(size=(n, 2171)).astype(np.float32), rng.normal(size=(n, 2)).astype(np.float32),
                 rng.uniform(-1, 1, size=(n, 4)).astype(np.float32), ep, t, k)  # fmt: skip


def test_joined_demonstrations_keep_each_parts_windows():
    """Two parts whose episode ids collide (both 0 and 1): joined, every sample's window is the one its
    own part builds (no window reaches into the other part's episode of the same id)."""
    rng = np.random.default_rng(0)
    a, b = _demos(rng, [0, 1], [4, 2]), _demos(rng, [0, 1], [1, 5])
    joined = dagger.concat([a, b])
    assert len(set(joined.episode[:6]) & set(joined.episode[6:])) == 0
    np.testing.assert_array_equal(joined.windows(), np.concatenate([a.windows(), b.windows()]))
    np.testing.assert_array_equal(joined.action, np.concatenate([a.action, b.action]))
    with pytest.raises(ValueError, match="different histories"):
        dagger.concat([a, _demos(rng, [0], [3], k=2)])
    with pytest.raises(ValueError, match="no demonstrations"):
        dagger.concat([])
