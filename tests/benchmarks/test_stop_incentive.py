"""benchmarks/stop_incentive.py: returns-to-go against direct sums, the stop comparison by hand."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import stop_incentive  # noqa: E402


def test_returns_to_go_are_each_episodes_own_discounted_sums():
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(3, 12))
    active = np.ones((3, 12), bool)
    active[1, 7:] = False  # scene 1's episode ended at its step 6
    active[2, 1:] = False
    rewards[~active] = 99.0  # a finished scene's records must not count
    gamma = 0.9
    g = stop_incentive.returns_to_go(rewards, active, gamma)
    for b in range(3):
        n = int(active[b].sum())
        for t in range(12):
            want = sum(gamma ** (k - t) * rewards[b, k] for k in range(t, n)) if t < n else 0.0
            np.testing.assert_allclose(g[b, t], want, rtol=1e-12, atol=1e-12)


def test_a_stop_beats_going_on_where_the_return_to_go_is_below_minus_the_penalty():
    # scene 0: -1 a step for 4 steps, then a safety stop (already penalised 2 by the env) at step 4;
    # scene 1: +1 a step, never ends within the 6 steps (only steps before the tail count)
    rewards = np.array([[-1.0, -1.0, -1.0, -1.0, -1.0 - 2.0, 0.0], [1.0] * 6])
    active = np.array([[True] * 5 + [False], [True] * 6])
    failed = np.zeros((2, 6), bool)
    failed[0, 4] = True
    ended = np.array([True, False])
    out, counted = stop_incentive.stop_incentive(rewards, failed, active, ended, gamma=1.0, penalties=[0.0, 3.5, 10.0],
                                                 env_penalty=2.0, tail=2)  # fmt: skip
    # scene 0 counts all 5 steps (ended: exact), scene 1 its first 4
    assert counted.sum() == 9 and counted[0, :5].all() and not counted[1, 4:].any()
    # scene 0 ends in a stop whatever P: G_t = -(5 - t) - P < -P at every step (a stop now saves the
    # -1 steps before its own); scene 1's G_t = 6 - t > 0 > -P
    assert out[0.0] == pytest.approx(5 / 9)
    assert out[10.0] == pytest.approx(5 / 9)
    # its last step paying 4 (before the env's penalty of 2): G_t = -(4 - t) + 4 - P = t - P, a stop never better
    rewards2 = rewards.copy()
    rewards2[0, 4] = 4.0 - 2.0
    out2, _ = stop_incentive.stop_incentive(rewards2, failed, active, ended, gamma=1.0, penalties=[0.0, 3.5],
                                            env_penalty=2.0, tail=2)  # fmt: skip
    assert out2[0.0] == 0.0 and out2[3.5] == 0.0
    # a time-out at -1 a step (no failure): G_t = -(6 - t), below -P where 6 - t > P: P decides
    out3, _ = stop_incentive.stop_incentive(-np.ones((1, 6)), np.zeros((1, 6), bool), np.ones((1, 6), bool),
                                            np.array([True]), gamma=1.0, penalties=[0.0, 3.5, 6.0], env_penalty=0.0,
                                            tail=0)  # fmt: skip
    assert out3 == {0.0: 1.0, 3.5: pytest.approx(3 / 6), 6.0: 0.0}


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\[B, T\] alike"):
        stop_incentive.stop_incentive(np.zeros((2, 3)), np.zeros((2, 4), bool), np.ones((2, 3), bool),
                                      np.ones(2, bool), 0.9, [0.0], 0.0, 0)  # fmt: skip


def test_rescored_terms_equal_the_envs_reward_function_under_the_other_weights():
    from tactful_jax.envs.rewards import RewardWeights, tactile_reward

    rng = np.random.default_rng(3)
    shape, horizon = (3, 50), 2000
    new_points = rng.integers(0, 40, shape) * (rng.random(shape) < 0.3)
    new_voxels = (rng.random(shape) < 0.4).astype(np.int64)
    chamfer = np.where(rng.random(shape) < 0.5, np.inf, rng.uniform(0.005, 0.3, shape))
    t = np.tile(np.arange(1, 51), (3, 1)) * 37
    unstable = np.zeros(shape)
    unstable[1, 10] = 1.0
    recorded = RewardWeights(n_max=128.0, v_max=1.0, failure_penalty=60.0)
    terms = tactile_reward(recorded, t, horizon, new_points, new_voxels, chamfer)
    r = {"r_contact": np.asarray(terms.contact, np.float64), "r_explore": np.asarray(terms.explore, np.float64),
         "r_recon": np.asarray(terms.recon, np.float64), "steps": t, "unstable": unstable}  # fmt: skip
    for other in (recorded, RewardWeights(n_max=1.0, v_max=171000.0, alpha_max=0.9, lambda_min=0.0, use_explore=0.0)):
        got = stop_incentive.rescored_terms(r, recorded, other, horizon).total
        want = np.where(unstable > 0, 0.0, np.asarray(tactile_reward(other, t, horizon, new_points, new_voxels,
                                                                     chamfer).total))  # fmt: skip
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)
    with pytest.raises(ValueError, match="chamfer_max_m cannot change"):
        stop_incentive.rescored_terms(r, recorded, RewardWeights(chamfer_max_m=0.2), horizon)


def test_reward_sets_change_only_their_fields_and_bad_ones_are_refused():
    from tactful_jax.agents.experiment import ExperimentConfig, RewardTuning
    from tactful_jax.envs.rewards import RewardWeights

    exp = ExperimentConfig(reward=RewardTuning(failure_penalty=60.0, alpha_max=0.4))
    env_w = exp.reward.weights(128.0, terms=("contact", "recon"))
    w = stop_incentive.reward_set_weights(exp, env_w, {"v_max": 171000, "n_max": 1})
    assert (float(w.v_max), float(w.n_max), float(w.failure_penalty), float(w.alpha_max)) == (171000.0, 1.0, 60.0, 0.4)
    assert (float(w.use_contact), float(w.use_explore), float(w.use_recon)) == (1.0, 0.0, 1.0)  # the terms kept
    assert float(stop_incentive.reward_set_weights(exp, env_w, {}).n_max) == 128.0  # N_max None: the task's
    assert isinstance(w, RewardWeights)
    for bad, match in (({"vmax": 1}, "vmax"), ({"v_max": 0}, "v_max must be a number > 0"), ([1], "not a set")):
        with pytest.raises(ValueError, match=match):
            stop_incentive.reward_set_weights(exp, env_w, bad)


def test_phase_rates_count_the_active_steps_of_each_phase():
    values = np.array([[0.0, 1.0, 0.0, 2.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0, 5.0, 1.0]])
    active = np.ones((2, 6), bool)
    active[1, 3:] = False  # scene 1's episode ended at its step 2: its later values must not count
    out = stop_incentive.phase_rates(values, active, [0, 2, 5, 6])
    # [0, 2): 1 of scene 0's 2 and 1 of scene 1's 2; [2, 5): 1 of scene 0's 3, 0 of scene 1's 1; [5, 6): scene 0's 0
    assert out[0] == ((0, 2), 0.5, 4) and out[1] == ((2, 5), 0.25, 4) and out[2] == ((5, 6), 0.0, 1)
    assert np.isnan(stop_incentive.phase_rates(values, np.zeros((2, 6), bool), [0, 6])[0][1])
