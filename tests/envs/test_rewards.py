import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactful_jax.envs import RewardTuning, RewardWeights, reward_schedule, tactile_reward


def test_schedule_matches_paper_at_0_half_and_end():
    w = RewardWeights()
    T = 2000
    for t, expected in [(0, (0.1, 0.7, 0.2)), (1000, (0.3, 0.4, 0.4)), (2000, (0.5, 0.1, 0.6))]:
        np.testing.assert_allclose(reward_schedule(w, t, T), expected, rtol=1e-6)


def test_reward_terms_by_hand():
    w = RewardWeights(n_max=100.0, v_max=2.0, chamfer_max_m=0.05)
    r = tactile_reward(w, 1000, 2000, new_points=10, new_voxels=1, chamfer_m=0.02)
    # alpha 0.3 * 0.1 + beta 0.4 * 0.5 - lambda 0.4 * 0.4
    np.testing.assert_allclose(r.total, 0.3 * 0.1 + 0.4 * 0.5 - 0.4 * 0.4, rtol=1e-6)
    np.testing.assert_allclose([r.contact, r.explore, r.recon], [0.1, 0.5, 0.4], rtol=1e-6)
    # No reconstruction yet (inf) costs the full lambda.
    np.testing.assert_allclose(tactile_reward(w, 0, 2000, 0, 0, jnp.inf).total, -0.2, rtol=1e-6)


def test_ablations_vmap_over_weights_without_recompiling():
    traces = []

    def f(w):
        traces.append(1)
        return tactile_reward(w, 500, 2000, 5, 1, 0.03).total

    # Reward pairs of the paper's Table II, as one vmapped batch of weights.
    on = jnp.array([[1, 1, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1]], jnp.float32)
    ws = RewardWeights(use_contact=on[:, 0], use_explore=on[:, 1], use_recon=on[:, 2])
    ws = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (4,)), ws)
    out = np.asarray(jax.jit(jax.vmap(f))(ws))
    full = tactile_reward(RewardWeights(), 500, 2000, 5, 1, 0.03)
    expected = [
        full.total,
        full.alpha * full.contact + full.beta * full.explore,
        full.alpha * full.contact - full.lam * full.recon,
        full.beta * full.explore - full.lam * full.recon,
    ]
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert len(traces) == 1


def test_failure_penalty_is_subtracted_on_the_failing_step_only():
    w = RewardTuning(failure_penalty=3.0, v_max=2.0).weights(100, ("contact", "recon"))
    assert (w.n_max, w.v_max, w.failure_penalty) == (100.0, 2.0, 3.0)
    assert (w.use_contact, w.use_explore, w.use_recon) == (1.0, 0.0, 1.0)
    go_on = tactile_reward(w, 1000, 2000, new_points=10, new_voxels=1, chamfer_m=0.05)
    stop = tactile_reward(w, 1000, 2000, new_points=10, new_voxels=1, chamfer_m=0.05, failed=True)
    # alpha 0.3 * 10 / 100 - lambda 0.4 * 0.05 / 0.1 (explore off)
    np.testing.assert_allclose(go_on.total, 0.03 - 0.2, rtol=1e-6)
    np.testing.assert_allclose([stop.total, stop.failure, go_on.failure], [0.03 - 0.2 - 3.0, 3.0, 0.0], rtol=1e-6)
    # batched, as the env's vmap sees it
    failed = jnp.array([False, True, False])
    batch = jax.vmap(lambda f: tactile_reward(w, 1000, 2000, 10, 1, 0.05, failed=f).total)(failed)
    np.testing.assert_allclose(batch, [go_on.total, stop.total, go_on.total], rtol=1e-6)
    # no penalty by default (the paper names none)
    assert tactile_reward(RewardWeights(), 0, 2000, 0, 0, jnp.inf, failed=True).total == pytest.approx(-0.2)


@pytest.mark.parametrize("bad", [{"v_max": 0.0}, {"chamfer_max_m": -0.1}, {"failure_penalty": -1.0}, {"n_max": 0},
                                 {"alpha_min": "0.1"}, {"beta_max": True}])  # fmt: skip
def test_bad_reward_config_is_refused_naming_the_field(bad):
    (name,) = bad
    with pytest.raises(ValueError, match=f"bad reward config: {name}"):
        RewardTuning(**bad)


def test_the_experiments_reward_config_reaches_the_env():
    import argparse

    from tactful_jax.cli import learn

    ns = argparse.Namespace(config="experiment_smoke", set='{"reward": {"failure_penalty": 7, "v_max": 0.5}, '
                            '"reward_pair": ["contact", "recon"]}')  # fmt: skip
    exp = learn._experiment(ns)
    w = learn._env(exp).weights
    assert (w.failure_penalty, w.v_max, w.n_max) == (7.0, 0.5, 64.0)  # N_max: the smoke task's points a step
    assert (w.use_contact, w.use_explore, w.use_recon) == (1.0, 0.0, 1.0)
    assert (w.alpha_min, w.beta_max, w.lambda_max) == (0.1, 0.7, 0.6)
    exp = learn._experiment(argparse.Namespace(config="experiment_smoke", set='{"reward": {"n_max": 4}}'))
    assert RewardTuning(n_max=4.0).weights(64).n_max == 4.0 and exp.reward.weights(64).n_max == 4.0
    with pytest.raises(ValueError, match="unknown config key reward"):
        learn._experiment(argparse.Namespace(config="experiment_smoke", set='{"reward": {"penalty": 1}}'))
