"""Losses against hand-computed values; networks; BC and PPO on a trivial env; exact resume."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from toy_env import A, D, K, ToyEnv

from tactful_jax import checkpoints
from tactful_jax.agents import losses
from tactful_jax.agents.bc import BCConfig, train_bc
from tactful_jax.agents.ppo import PPOConfig, adapt_learning_rate, current_learning_rate, learning_rate, make_ppo
from tactful_jax.agents.rollout import Demos
from tactful_jax.envs.bin_search import OBS_SIZE
from tactful_jax.networks import PolicyConfig, make_policy_networks, split_observation

TINY = PolicyConfig(width=16, layers=1, heads=2, head_hidden=(32,))


# ----------------------------------------------------------------------------- losses
def test_gae_matches_a_hand_computed_rollout():
    # T = 3, B = 1; gamma 0.5, lambda 0.5; termination at t=1 (no bootstrap across it).
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[0.5], [1.0], [1.5]])
    boot = jnp.array([2.0])
    term = jnp.array([[0.0], [1.0], [0.0]])
    trunc = jnp.zeros((3, 1))
    targets, adv = losses.gae(r, v, boot, term, trunc, discount=0.5, lambda_=0.5)
    d2 = 3.0 + 0.5 * 2.0 - 1.5  # 2.5
    d1 = 2.0 + 0.0 - 1.0  # 1.0 (terminal)
    d0 = 1.0 + 0.5 * 1.0 - 0.5  # 1.0
    a2, a1 = d2, d1  # done at t=1 cuts the recursion from t=2
    a0 = d0 + 0.25 * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(targets[:, 0], np.array([a0, a1, a2]) + np.array([0.5, 1.0, 1.5]), rtol=1e-6)
    # A truncated step contributes no delta and stops the recursion.
    _, adv_t = losses.gae(r, v, boot, jnp.zeros((3, 1)), term, discount=0.5, lambda_=0.5)
    np.testing.assert_allclose(adv_t[:, 0], [d0, 0.0, d2], rtol=1e-6)


def test_ppo_clip_value_kl_and_bc_losses():
    lp_old = jnp.zeros(4)
    lp = jnp.log(jnp.array([1.5, 0.5, 1.1, 0.9]))
    adv = jnp.array([1.0, 1.0, -1.0, -1.0])
    # rho = 1.5 (A>0) -> clipped to 1.2; 0.5 (A>0) -> 0.5; 1.1 (A<0) -> -1.1; 0.9 (A<0) -> min(-0.9, -0.9)
    expected = -np.mean([1.2, 0.5, -1.1, -0.9])
    assert float(losses.ppo_policy_loss(lp, lp_old, adv, 0.2)) == pytest.approx(expected, rel=1e-6)
    assert float(losses.value_loss(jnp.array([1.0, 3.0]), jnp.array([0.0, 1.0]))) == pytest.approx(0.5 * 2.5)
    rho = np.array([1.5, 0.5, 1.1, 0.9])
    assert float(losses.approx_kl(lp, lp_old)) == pytest.approx(np.mean(rho - 1 - np.log(rho)), rel=1e-5)
    pred, exp = jnp.array([[1.0, 0.0], [0.0, 0.0]]), jnp.array([[0.0, 0.0], [0.0, 2.0]])
    assert float(losses.bc_loss(pred, exp)) == pytest.approx((1.0 + 4.0) / 2)


# ----------------------------------------------------------------------------- networks
def test_networks_shapes_and_masked_history():
    nets = make_policy_networks(TINY, K, D, A, 1)
    params = nets.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, K * D + K + 1))
    obs = obs.at[:, K * D : K * D + K].set(jnp.array([0.0, 1.0]))
    policy = obs[:, : K * D + K]
    assert nets.actor_logits(params, policy).shape == (5, 2 * A)
    assert nets.value(params, obs).shape == (5,)
    a = nets.mode(params, policy)
    assert np.all(np.abs(np.asarray(a)) < 1)
    # An invalid history slot does not change the output.
    changed = policy.at[:, :D].set(100.0)
    np.testing.assert_allclose(nets.actor_logits(params, changed), nets.actor_logits(params, policy), atol=1e-5)
    hist, mask, extra = split_observation(obs, K, D)
    assert hist.shape == (5, K, D) and mask.shape == (5, K) and extra.shape == (5, 1)
    with pytest.raises(ValueError, match="fewer than"):
        split_observation(obs[:, :3], K, D)
    with pytest.raises(ValueError, match="divisible"):
        PolicyConfig(width=10, heads=4)


# ----------------------------------------------------------------------------- BC and PPO on the toy env
def _expert_data(n):
    env = ToyEnv()
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    return states.obs["privileged_state"], states.pipeline_state.goal


def test_bc_fits_a_scripted_policy():
    obs, actions = _expert_data(512)
    nets = make_policy_networks(TINY, K, D, A, 1)
    res = train_bc(nets, obs, actions, BCConfig(policy=TINY, epochs=60, batch_size=64, learning_rate=3e-3))
    assert float(res.val_loss[-1]) < 0.1 * float(res.val_loss[0])
    assert float(res.val_loss[-1]) < 0.01  # mean squared action error, actions in (-0.8, 0.8)
    with pytest.raises(ValueError, match="same N"):
        train_bc(nets, obs, actions[:10], BCConfig(policy=TINY))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        train_bc(nets, obs, actions * 5, BCConfig(policy=TINY))


def test_bc_fits_the_expert_actions_clipped_to_target_max():
    """Bang-bang experts (every command at +-1, the goal's sign): the fit's mean actions reach out
    toward the bounds (the network's pre-tanh outputs grow without limit); with target_max 0.5 they
    settle at +-0.5 (pre-tanh atanh(0.5) = 0.55), and both losses are against the clipped commands."""
    from tactful_jax.agents.ppo import normalize_observations

    obs, goal = _expert_data(512)
    bang = jnp.where(goal >= 0, 1.0, -1.0)
    nets = make_policy_networks(TINY, K, D, A, 1)
    cfg = BCConfig(policy=TINY, epochs=40, batch_size=64, learning_rate=3e-3)
    fits = {m: train_bc(nets, obs, bang, dataclasses.replace(cfg, target_max=m)) for m in (1.0, 0.5)}
    for m, res in fits.items():
        seen = normalize_observations(obs, res.normalizer)[..., : nets.policy_obs_size]
        logits, pred = nets.actor_logits(res.params, seen), np.asarray(nets.mode(res.params, seen))
        loc = np.abs(np.asarray(logits[..., :A]))
        if m == 1.0:
            assert np.mean(np.abs(pred)) > 0.85 and np.median(loc) > 1.5, (np.mean(np.abs(pred)), np.median(loc))
        else:
            np.testing.assert_allclose(np.median(np.abs(pred)), 0.5, atol=0.05)
            np.testing.assert_allclose(np.median(loc), np.arctanh(0.5), atol=0.1)
            assert float(res.val_loss[-1]) < 0.05  # against +-0.5 (against the unclipped +-1 it would be ~A * 0.25)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="target_max must lie in"):
            BCConfig(target_max=bad)


def test_bc_validation_split_keeps_earlier_samples_where_they_were():
    """Appending samples (DAgger's rounds) never moves an earlier one between the training and the
    validation set; about `fraction` of them is held out, and a fit reports the loss of exactly those."""
    from tactful_jax.agents.bc import validation_split
    from tactful_jax.agents.ppo import normalize_observations

    v1, t1 = (np.asarray(x) for x in validation_split(1000, 0.1, 3))
    v2, t2 = (np.asarray(x) for x in validation_split(2600, 0.1, 3))
    np.testing.assert_array_equal(v2[v2 < 1000], v1)
    np.testing.assert_array_equal(t2[t2 < 1000], t1)
    assert sorted([*v2, *t2]) == list(range(2600)) and 0.08 < len(v2) / 2600 < 0.12, len(v2)
    assert not np.array_equal(v1, np.asarray(validation_split(1000, 0.1, 4)[0]))  # the seed picks them
    assert validation_split(50, 0.0, 3)[0].shape == (0,)
    # the fit's validation loss is the mean squared error over exactly those samples
    obs, actions = _expert_data(300)
    nets = make_policy_networks(TINY, K, D, A, 1)
    res = train_bc(nets, obs, actions, BCConfig(policy=TINY, epochs=1, batch_size=64))
    val = np.asarray(validation_split(300, 0.1, 0)[0])
    seen = normalize_observations(obs, res.normalizer, TINY.obs_clip)[..., : nets.policy_obs_size]
    err = np.sum((np.asarray(nets.mode(res.params, seen)) - np.asarray(actions)) ** 2, -1)
    np.testing.assert_allclose(float(res.val_loss[-1]), err[val].mean(), rtol=1e-4)
    with pytest.raises(ValueError, match="no training samples"):
        train_bc(nets, obs[:3], actions[:3], BCConfig(policy=TINY, validation_fraction=0.99))


def test_bc_warm_start_goes_on_from_the_earlier_fit():
    """A warm fit (DAgger's `dagger_warm_start`) starts from the earlier fit's actor and keeps its
    normaliser: one more epoch on data the first fit has seen is about as good as the first fit's end
    and far better than one epoch from scratch; on other data its normaliser is still the first's."""
    obs, actions = _expert_data(512)
    nets = make_policy_networks(TINY, K, D, A, 1)
    cfg = BCConfig(policy=TINY, epochs=30, batch_size=64, learning_rate=3e-3)
    first = train_bc(nets, obs, actions, cfg)
    warm = train_bc(nets, obs, actions, cfg, init=first, epochs=1)
    cold = train_bc(nets, obs, actions, cfg, epochs=1)
    assert warm.train_loss.shape == (1,) and cold.train_loss.shape == (1,)
    assert float(warm.val_loss[0]) < 2 * float(first.val_loss[-1]) < 0.2 * float(cold.val_loss[0]), (
        float(warm.val_loss[0]), float(first.val_loss[-1]), float(cold.val_loss[0]))  # fmt: skip
    shifted = train_bc(nets, obs * 3.0 + 1.0, actions, cfg, init=first, epochs=1)
    jax.tree.map(np.testing.assert_array_equal, shifted.normalizer, first.normalizer)
    assert not np.allclose(train_bc(nets, obs * 3.0 + 1.0, actions, cfg, epochs=1).normalizer.mean,
                           first.normalizer.mean)  # fmt: skip
    with pytest.raises(ValueError, match="epochs >= 1"):
        train_bc(nets, obs, actions, cfg, epochs=0)
    with pytest.raises(ValueError, match="dagger_warm_epochs"):
        BCConfig(dagger_warm_epochs=0)


def _demos(lengths, k, n_extra, seed=0):
    """Episodes of random observations in time order, as `record=True` stores them."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    episode = np.repeat(np.arange(len(lengths)), lengths)
    t = np.concatenate([np.arange(m) for m in lengths])
    obs = rng.normal(size=(n, OBS_SIZE)).astype(np.float32) * rng.uniform(0.1, 3.0, OBS_SIZE).astype(np.float32)
    extra = rng.normal(size=(n, n_extra)).astype(np.float32)
    return Demos(obs, extra, rng.uniform(-0.9, 0.9, (n, A)).astype(np.float32), episode, t, k)


def test_bc_validation_loss_by_part_is_the_held_out_error_within_each_part():
    """A fit on two joined parts (DAgger's demonstrations and a round): its validation loss within each
    part against NumPy on the materialised windows, and their held-out-weighted mean is the fit's."""
    from tactful_jax.agents import dagger
    from tactful_jax.agents.bc import validation_loss_by_part, validation_split
    from tactful_jax.agents.ppo import normalize_observations

    k, n_extra = 3, 2
    parts = [_demos([60, 90], k, n_extra, seed=1), _demos([40, 130, 30], k, n_extra, seed=2)]
    parts[1] = dataclasses.replace(parts[1], action=np.clip(parts[1].action * 3, -1, 1))  # a harder part
    data = dagger.concat(parts)
    nets = make_policy_networks(TINY, k, OBS_SIZE, A, n_extra)
    cfg = BCConfig(policy=TINY, epochs=2, batch_size=32, validation_fraction=0.2)
    fit = train_bc(nets, data, jnp.asarray(data.action), cfg)
    got = validation_loss_by_part(nets, fit, data, [150, 200], cfg)
    val = np.asarray(validation_split(350, 0.2, cfg.seed)[0])
    windows = jnp.asarray(data.windows())
    seen = normalize_observations(windows, fit.normalizer, TINY.obs_clip)[..., : nets.policy_obs_size]
    err = np.sum((np.asarray(nets.mode(fit.params, seen)) - data.action) ** 2, -1)
    first, second = val[val < 150], val[val >= 150]
    np.testing.assert_allclose(got, [err[first].mean(), err[second].mean()], rtol=1e-4)
    assert got[1] > got[0]  # the round's actions are the larger
    mean = (got[0] * len(first) + got[1] * len(second)) / len(val)
    np.testing.assert_allclose(mean, float(fit.val_loss[-1]), rtol=1e-4)
    with pytest.raises(ValueError, match="do not make up"):
        validation_loss_by_part(nets, fit, data, [150, 199], cfg)


def test_bc_on_demos_builds_its_windows_a_minibatch_at_a_time(monkeypatch):
    """BC from `Demos` (windows rebuilt on the device per minibatch, the normaliser and the
    validation loss in padded chunks) is BC on the materialised windows in one piece; with no
    validation split its normaliser is the NumPy mean and std of every window."""
    from tactful_jax.agents import bc

    k, n_extra = 3, 2
    demos = _demos([7, 130, 1, 40, 95], k, n_extra)  # 273 samples: 245 train, 27 validation
    windows = demos.windows()
    nets = make_policy_networks(TINY, k, OBS_SIZE, A, n_extra)
    cfg = BCConfig(policy=TINY, epochs=2, batch_size=32)
    whole = train_bc(nets, jnp.asarray(windows), jnp.asarray(demos.action), cfg)
    monkeypatch.setattr(bc, "CHUNK", 50)  # 5 chunks (the last padded) of training rows, 1 of validation
    epochs = []
    chunked = train_bc(nets, demos, jnp.asarray(demos.action), cfg, on_epoch=lambda *e: epochs.append(e))
    assert [e[0] for e in epochs] == [0, 1] and epochs[-1][2] == pytest.approx(float(chunked.val_loss[-1]))
    np.testing.assert_allclose(chunked.normalizer.mean, whole.normalizer.mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(chunked.normalizer.std, whole.normalizer.std, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(chunked.train_loss, whole.train_loss, rtol=1e-4)
    np.testing.assert_allclose(chunked.val_loss, whole.val_loss, rtol=1e-4)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-6),
                 chunked.params["actor"], whole.params["actor"])  # fmt: skip
    all_rows = train_bc(nets, demos, jnp.asarray(demos.action), dataclasses.replace(cfg, validation_fraction=0.0))
    np.testing.assert_allclose(all_rows.normalizer.mean, windows.astype(np.float64).mean(0), rtol=1e-4, atol=1e-5)
    want_std = np.clip(windows.astype(np.float64).std(0), 1e-6, 1e6)
    np.testing.assert_allclose(all_rows.normalizer.std, want_std, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="do not match the networks"):
        train_bc(make_policy_networks(TINY, k + 1, OBS_SIZE, A, n_extra), demos, jnp.asarray(demos.action), cfg)
    with pytest.raises(ValueError, match="same N"):
        train_bc(nets, demos, jnp.asarray(demos.action[:-1]), cfg)


CFG = PPOConfig(policy=TINY, num_envs=64, unroll_length=8, num_minibatches=4, epochs=4, total_updates=40,
                learning_rate=3e-3, entropy_cost=0.0, target_kl=0.05)  # fmt: skip


@pytest.fixture(scope="module")
def ppo():
    return make_ppo(ToyEnv(), CFG, K, D)


@pytest.mark.parametrize("schedule", ["linear", "adaptive"])
def test_ppo_learns_the_trivial_env(ppo, schedule):
    if schedule == "adaptive":
        ppo = make_ppo(ToyEnv(), dataclasses.replace(CFG, lr_schedule="adaptive"), K, D)
    state = ppo.init(jax.random.PRNGKey(0))
    rewards = []
    for _ in range(CFG.total_updates):
        state, m = ppo.update(state)
        rewards.append(float(m["reward_per_step"]))
        assert np.isfinite(float(m["policy_loss"]))
    first, last = np.mean(rewards[:5]), np.mean(rewards[-5:])
    assert last > first + 0.15 and last > -0.1, (first, last)
    assert int(state.update) == CFG.total_updates
    assert float(state.env_steps) == CFG.total_updates * 64 * 8


def test_kl_early_stop_skips_updates():
    cfg = PPOConfig(policy=TINY, num_envs=64, unroll_length=8, num_minibatches=4, epochs=8, total_updates=5,
                    learning_rate=0.05, target_kl=1e-4)  # fmt: skip
    ppo = make_ppo(ToyEnv(), cfg, K, D)
    _, m = ppo.update(ppo.init(jax.random.PRNGKey(0)))
    assert float(m["early_stopped"]) == 1.0
    assert 0.0 < float(m["applied"]) < 1.0  # some steps ran, then the rest were skipped
    # the logged rate: minibatch i's is the linear schedule's at the steps taken before it (a skipped step takes none)
    steps, taken = cfg.epochs * cfg.num_minibatches, round(float(m["applied"]) * cfg.epochs * cfg.num_minibatches)
    hand = [cfg.learning_rate * (1 - min(i, taken) / (cfg.total_updates * steps)) for i in range(steps)]
    np.testing.assert_allclose(float(m["learning_rate"]), np.mean(hand), rtol=1e-5)


def test_the_adaptive_learning_rate_follows_the_kl(tmp_path):
    cfg = PPOConfig(lr_schedule="adaptive", target_kl=0.01, learning_rate=1e-3, lr_min=1e-4, lr_max=2e-3)
    for kl, want in [(0.03, 1e-3 / 1.5), (0.0201, 1e-3 / 1.5), (0.02, 1e-3), (0.01, 1e-3), (0.005, 1e-3),
                     (0.0049, 1.5e-3), (0.0, 1e-3), (np.nan, 1e-3), (np.inf, 1e-3 / 1.5)]:  # fmt: skip
        np.testing.assert_allclose(float(adapt_learning_rate(jnp.float32(1e-3), jnp.float32(kl), cfg)), want, rtol=1e-6)
    np.testing.assert_allclose(float(adapt_learning_rate(jnp.float32(1.2e-4), jnp.float32(1.0), cfg)), 1e-4)
    np.testing.assert_allclose(float(adapt_learning_rate(jnp.float32(1.9e-3), jnp.float32(1e-3), cfg)), 2e-3)
    with pytest.raises(ValueError, match="unknown lr_schedule 'cosine'"):
        PPOConfig(lr_schedule="cosine")
    with pytest.raises(ValueError, match="lr_min <= learning_rate <= lr_max"):
        PPOConfig(lr_schedule="adaptive", learning_rate=1e-6)
    # In PPO: a rate far too large for a tiny KL target is cut at every step whose KL (from the rollout policy,
    # measured before the step) is above 2 x target, i.e. all but the first (KL 0), and no step is skipped.
    cfg = PPOConfig(policy=TINY, num_envs=64, unroll_length=8, num_minibatches=4, epochs=8, total_updates=5,
                    learning_rate=0.05, target_kl=1e-4, lr_schedule="adaptive", lr_min=1e-12, lr_max=0.1)  # fmt: skip
    ppo = make_ppo(ToyEnv(), cfg, K, D)
    state, m = ppo.update(ppo.init(jax.random.PRNGKey(0)))
    n = cfg.epochs * cfg.num_minibatches
    rates = [cfg.learning_rate] + [cfg.learning_rate / 1.5**i for i in range(1, n)]
    np.testing.assert_allclose(float(m["learning_rate"]), np.mean(rates), rtol=1e-5)
    np.testing.assert_allclose(float(current_learning_rate(cfg, state.opt_state)), rates[-1], rtol=1e-5)
    assert float(m["applied"]) == 1.0 and float(m["early_stopped"]) == 0.0
    # the rate is in the checkpoint: a resumed run goes on from it
    checkpoints.save(tmp_path, 1, state, cfg)
    _, restored = checkpoints.restore_latest(tmp_path, ppo.init(jax.random.PRNGKey(1)))
    assert float(current_learning_rate(cfg, restored.opt_state)) == float(current_learning_rate(cfg, state.opt_state))


@pytest.mark.parametrize("schedule", ["linear", "adaptive"])
def test_critic_warmup_updates_fit_the_critic_alone_then_the_actor_too(schedule):
    cfg = dataclasses.replace(CFG, critic_warmup_updates=2, lr_schedule=schedule, entropy_cost=0.01, lr_min=1e-5)
    ppo = make_ppo(ToyEnv(), cfg, K, D)
    start = ppo.init(jax.random.PRNGKey(4))
    state, trained, rates = start, [], []
    for _ in range(3):
        before = state
        state, m = ppo.update(state)
        trained.append(float(m["actor_trained"]))
        rates.append(float(current_learning_rate(cfg, state.opt_state)))
        moved = {part: max(float(jnp.max(jnp.abs(x - y))) for x, y in
                           zip(jax.tree.leaves(state.params[part]), jax.tree.leaves(before.params[part]), strict=True))
                 for part in ("actor", "critic")}  # fmt: skip
        assert moved["critic"] > 0
        assert (moved["actor"] == 0) == (int(before.update) < 2), (int(before.update), moved)
    assert trained == [0.0, 0.0, 1.0]
    if schedule == "adaptive":  # held during the warm-up (the KL there is 0: the rule would raise it every step)
        assert rates[:2] == [pytest.approx(cfg.learning_rate, rel=1e-6)] * 2 and rates[2] != rates[1]
    with pytest.raises(ValueError, match="critic_warmup_updates must be an int >= 0"):
        PPOConfig(critic_warmup_updates=-1)


def test_stagger_starts_cut_each_scenes_first_episode_at_a_random_length_and_leave_it_uncounted():
    # ToyEnv ends its episodes after 8 steps; the wrapper truncates them at 6. A scene whose first
    # episode starts at wrapper step t0 sees it cut after 6 - t0 steps, then full 6-step episodes.
    cfg = dataclasses.replace(CFG, episode_length=6, stagger_starts=True)
    ppo = make_ppo(ToyEnv(), cfg, K, D)
    state = ppo.init(jax.random.PRNGKey(2))
    t0 = np.asarray(state.env_state.info["steps"]).astype(int)
    assert t0.min() >= 0 and t0.max() <= 5 and len(set(t0.tolist())) >= 4  # spread over 0..5
    np.testing.assert_array_equal(np.asarray(state.env_state.info["stagger_cut"]), (t0 > 0).astype(np.float32))
    _, m = ppo.update(state)  # one rollout of 8 steps
    # every scene's first episode ends within the 8 steps (at 6 - t0); a second one (6 steps more) where t0 >= 4
    assert float(m["episodes_done"]) == cfg.num_envs + np.sum(t0 >= 4)
    assert float(m["episodes_cut"]) == np.sum(t0 > 0)
    assert float(m["episodes_ended"]) == np.sum(t0 == 0) + np.sum(t0 >= 4)
    plain = make_ppo(ToyEnv(), dataclasses.replace(cfg, stagger_starts=False), K, D).init(jax.random.PRNGKey(2))
    assert not np.asarray(plain.env_state.info["steps"]).any() and "stagger_cut" not in plain.env_state.info


def test_resume_from_checkpoint_gives_the_same_next_update(ppo, tmp_path):
    state = ppo.init(jax.random.PRNGKey(3))
    state, _ = ppo.update(state)
    checkpoints.save(tmp_path, 1, state, CFG)
    _, restored = checkpoints.restore_latest(tmp_path, ppo.init(jax.random.PRNGKey(99)))
    a, ma = ppo.update(state)
    b, mb = ppo.update(restored)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(ma["policy_loss"]) == float(mb["policy_loss"])
    # an abstract template (nothing built: what `tactful eval` restores with) gives the same state
    _, from_shapes = checkpoints.restore_latest(tmp_path, jax.eval_shape(ppo.init, jax.random.PRNGKey(99)))
    for x, y in zip(jax.tree.leaves(restored), jax.tree.leaves(from_shapes), strict=True):
        assert isinstance(y, jax.Array) and x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(checkpoints.CheckpointError, match="no checkpoints"):
        checkpoints.restore_latest(tmp_path / "missing", state)


def test_an_abstract_template_restores_every_leaf_as_a_device_array(tmp_path):
    """Orbax keeps no zero-size arrays (MJX's empty `act`): the stand-in and its removal also work
    from shapes alone, and every leaf comes back as a jax array of the saved shape and dtype."""
    state = {"w": jnp.arange(6.0).reshape(2, 3), "act": jnp.zeros((4, 0), jnp.float32), "n": jnp.int32(7)}
    checkpoints.save(tmp_path, 2, state)
    step, restored = checkpoints.restore_latest(tmp_path, jax.eval_shape(lambda: state))
    assert step == 2
    for name, x in state.items():
        y = restored[name]
        assert isinstance(y, jax.Array) and y.shape == x.shape and y.dtype == x.dtype, name
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


def test_a_longer_run_is_the_same_program_with_its_own_learning_rate(ppo, tmp_path):
    # The schedule is optax's linear decay to 0 over total_updates x epochs x minibatches steps.
    steps = CFG.total_updates * CFG.epochs * CFG.num_minibatches
    for total, count in [(None, 0), (None, 1), (None, steps // 2), (None, steps - 1), (None, steps), (None, steps + 9),
                         (2 * CFG.total_updates, steps)]:  # fmt: skip
        n = (total or CFG.total_updates) * CFG.epochs * CFG.num_minibatches
        ref = optax.linear_schedule(CFG.learning_rate, 0.0, n)(count)
        np.testing.assert_allclose(float(learning_rate(CFG, total)(count)), float(ref), rtol=1e-6, atol=1e-12)
    # Extending a run (`tactful train --resume` with a larger total_updates) compiles nothing new: the run
    # length is an input of the program, not a constant in it, and a restored state is the same kind of
    # argument as a fresh one (no weak types, committed to the device), so the persistent cache's key is equal.
    longer = make_ppo(ToyEnv(), dataclasses.replace(CFG, total_updates=3 * CFG.total_updates), K, D)
    state, _ = ppo.update(ppo.init(jax.random.PRNGKey(5)))
    checkpoints.save(tmp_path, 1, state, CFG)
    _, restored = checkpoints.restore_latest(tmp_path, longer.init(jax.random.PRNGKey(6)))
    text = lambda p, s, n: p.update_until.lower(s, jnp.int32(n)).as_text()  # noqa: E731
    assert text(ppo, state, CFG.total_updates) == text(longer, restored, 3 * CFG.total_updates)
    # ...and its updates are the longer schedule's: exactly a PPO built for it from the start, not the short one's.
    a, _ = ppo.update_until(state, jnp.int32(3 * CFG.total_updates))
    b, _ = longer.update(state)
    c, _ = ppo.update(state)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    leaves = zip(jax.tree.leaves(a.params), jax.tree.leaves(c.params), strict=True)
    assert max(float(jnp.max(jnp.abs(x - y))) for x, y in leaves) > 0


def test_the_losses_see_the_observations_as_the_rollout_policy_did():
    """A BC warm start from narrow demonstrations (goals shown a tenth of the env's size) whose
    normaliser is theirs: the env's observations land far out (`obs_abs_max`) and the BC actor acts
    on them. The losses see them as it did, so the KL from the rollout policy after a few steps (8,
    at a large rate) stays small, although the normaliser's update (after the steps) moves that
    policy a long way on its own samples (`normalizer_kl`). Normalising the rollout afresh under the
    updated normaliser puts its samples in the far tails of the policy being trained."""
    env = ToyEnv()
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 512))
    goal = states.pipeline_state.goal
    obs = jax.vmap(env.step)(states, goal).obs["privileged_state"]  # both history slots filled
    narrow = jnp.ones(obs.shape[-1]).at[jnp.array([0, 1, D, D + 1, K * D + K])].set(0.1)
    nets = make_policy_networks(TINY, K, D, A, 1)
    bc = train_bc(nets, obs * narrow, goal, BCConfig(policy=TINY, epochs=30, batch_size=64, learning_rate=3e-3))
    cfg = PPOConfig(policy=TINY, num_envs=64, unroll_length=8, num_minibatches=4, epochs=2, total_updates=5,
                    learning_rate=1e-2, target_kl=1e6)  # fmt: skip
    ppo = make_ppo(ToyEnv(), cfg, K, D, init_params={"actor": bc.params["actor"]}, init_normalizer_state=bc.normalizer)
    state, m = ppo.update(ppo.init(jax.random.PRNGKey(0)))
    # the reset's empty history slot and its mask, constant in the demonstrations: at the normaliser's 1e-6 std floor
    assert float(m["obs_abs_max"]) > 1e5, float(m["obs_abs_max"])
    assert float(m["normalizer_kl"]) > 0.1, float(m["normalizer_kl"])
    assert float(m["approx_kl"]) < 0.25, float(m["approx_kl"])  # 0.09 here; 0.57 under the updated normaliser
    # the next rollout's normaliser: the BC one updated with this rollout's observations
    count = lambda n: int(np.asarray(n.count))  # noqa: E731
    assert count(state.normalizer) == count(bc.normalizer) + cfg.num_envs * cfg.unroll_length
    # obs_clip: the networks (rollout and losses) see each normalised value within +-5; obs_std_min:
    # the update's standard deviations at least 0.5 (the history mask, 1 but where an episode reset,
    # has a running std far below it: ignoring the floor leaves it there)
    clipped = dataclasses.replace(cfg, policy=dataclasses.replace(TINY, obs_clip=5.0, obs_std_min=0.5))
    warm = {"init_params": {"actor": bc.params["actor"]}, "init_normalizer_state": bc.normalizer}
    ppo = make_ppo(ToyEnv(), clipped, K, D, **warm)
    sc, mc = ppo.update(ppo.init(jax.random.PRNGKey(0)))
    assert float(mc["obs_abs_max"]) == 5.0
    assert float(np.min(np.asarray(sc.normalizer.std))) == 0.5
    # update_normalizer False: BC's normaliser stays as it was
    ppo = make_ppo(ToyEnv(), dataclasses.replace(cfg, update_normalizer=False), K, D, **warm)
    frozen, mf = ppo.update(ppo.init(jax.random.PRNGKey(0)))
    assert count(frozen.normalizer) == count(bc.normalizer) and "normalizer_kl" not in mf
    np.testing.assert_array_equal(np.asarray(frozen.normalizer.std), np.asarray(bc.normalizer.std))


def test_observations_are_normalised_then_clipped_for_bc_and_ppo():
    from tactful_jax.agents.ppo import add_to_normalizer, init_normalizer, normalize_observations

    x = jax.random.normal(jax.random.PRNGKey(0), (64, 5)) * jnp.array([1.0, 0.1, 3.0, 0.02, 1.0]) + 0.5
    norm = add_to_normalizer(init_normalizer(5), x[:32], PolicyConfig())
    mean, std = np.asarray(x[:32], np.float64).mean(0), np.asarray(x[:32], np.float64).std(0)
    want = (np.asarray(x) - mean) / std
    np.testing.assert_allclose(np.asarray(normalize_observations(x, norm)), want, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(np.asarray(normalize_observations(x, norm, 1.5)), np.clip(want, -1.5, 1.5), rtol=1e-3,
                               atol=1e-3)  # fmt: skip
    # obs_std_min: the 0.02-wide feature is divided by the floor 0.05, the others by their own std
    floored = add_to_normalizer(init_normalizer(5), x[:32], PolicyConfig(obs_std_min=0.05))
    assert std[3] < 0.05 < std.min(where=np.arange(5) != 3, initial=np.inf)
    want = (np.asarray(x) - mean) / np.maximum(std, 0.05)
    np.testing.assert_allclose(np.asarray(normalize_observations(x, floored)), want, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="obs_clip must be > 0"):
        PolicyConfig(obs_clip=0.0)
    with pytest.raises(ValueError, match="obs_std_min must be > 0"):
        PolicyConfig(obs_std_min=0.0)
    # BC fits its actor on the clipped values: a clip that bites changes what it learns
    obs, actions = _expert_data(256)
    nets = make_policy_networks(TINY, K, D, A, 1)
    fit = lambda policy: train_bc(nets, obs, actions, BCConfig(policy=policy, epochs=2, batch_size=64))  # noqa: E731
    a, b = fit(TINY), fit(dataclasses.replace(TINY, obs_clip=0.3))
    assert float(b.val_loss[-1]) != float(a.val_loss[-1])
    c = fit(dataclasses.replace(TINY, obs_clip=1e4))  # never reached: the same fit as no clip
    np.testing.assert_allclose(float(c.val_loss[-1]), float(a.val_loss[-1]), rtol=1e-6)
    # BC's normaliser under obs_std_min: the same statistics, each std at least the floor (the reset's
    # empty history slot and its mask are constant here, at Brax's 1e-6 without it)
    f = fit(dataclasses.replace(TINY, obs_std_min=0.5))
    assert float(np.min(np.asarray(a.normalizer.std))) < 1e-5
    np.testing.assert_array_equal(np.asarray(f.normalizer.mean), np.asarray(a.normalizer.mean))
    np.testing.assert_allclose(np.asarray(f.normalizer.std), np.maximum(np.asarray(a.normalizer.std), 0.5), rtol=1e-6)


def test_warm_start_from_bc_keeps_the_actor_and_normaliser():
    obs, actions = _expert_data(256)
    nets = make_policy_networks(TINY, K, D, A, 1)
    bc = train_bc(nets, obs, actions, BCConfig(policy=TINY, epochs=2, batch_size=64))
    ppo = make_ppo(ToyEnv(), CFG, K, D, init_params={"actor": bc.params["actor"]}, init_normalizer_state=bc.normalizer)
    state = ppo.init(jax.random.PRNGKey(0))
    for x, y in zip(jax.tree.leaves(state.params["actor"]), jax.tree.leaves(bc.params["actor"]), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(np.asarray(state.normalizer.mean), np.asarray(bc.normalizer.mean))


def test_episode_means_skip_the_no_reconstruction_sentinel():
    """Episode Chamfer averages only episodes that ended with a reconstruction (the env writes -1
    without one), and is NaN where no such episode ended."""
    import jax.numpy as jnp

    from tactful_jax.agents.ppo import _masked_mean

    chamfer = jnp.array([0.02, -1.0, 0.04, 0.5])
    done = jnp.array([1.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(_masked_mean(chamfer, done * (chamfer >= 0)), 0.03, rtol=1e-6)
    assert np.isnan(_masked_mean(chamfer, jnp.zeros(4)))


def test_minutes_to_target_pools_the_newest_updates_with_enough_episodes():
    """Hand-pooled: after each update, the newest whole updates with >= 60 ended episodes; a run
    that went on from an earlier checkpoint replaces the records it logged again."""
    from tactful_jax.agents.ppo import minutes_to_target

    rec = lambda u, n, s, t: {"update": u, "episodes_ended": n, "episode_success": s, "train_s": t}  # noqa: E731
    first = [rec(1, 0, float("nan"), 60), rec(2, 40, 0.5, 120), rec(3, 30, 1.0, 180), rec(4, 40, 0.75, 240)]
    got = minutes_to_target(first, target=0.8, window=60)
    # update 3: updates 2-3, (20 + 30) / 70; update 4: updates 3-4, (30 + 30) / 70
    assert got["update"] == 4 and got["minutes"] == pytest.approx(4.0) and got["success"] == pytest.approx(60 / 70)
    assert got["best"] == pytest.approx(60 / 70) and got["best_update"] == 4
    assert got["updates"] == 4 and got["minutes_total"] == pytest.approx(4.0)
    assert minutes_to_target(first, target=0.9, window=60)["update"] is None
    assert minutes_to_target(first, target=0.7, window=70)["update"] == 3  # updates 2-3 hold exactly 70
    assert minutes_to_target(first[:2], target=0.5, window=60)["best"] is None  # 40 episodes < 60
    # resumed from update 2's checkpoint: update 3 again, with another outcome; the old 4 is gone
    again = first + [rec(3, 30, 0.0, 300)]
    got = minutes_to_target(again, target=0.8, window=60)
    assert got["update"] is None and got["success"] is None and got["updates"] == 3
    assert got["best"] == pytest.approx(20 / 70) and got["best_update"] == 3
    assert got["minutes_total"] == pytest.approx(5.0)
    with pytest.raises(ValueError, match="episodes_ended and train_s"):
        minutes_to_target([{"update": 1, "episode_success": 0.5}], target=0.5)
    with pytest.raises(ValueError, match="target must be"):
        minutes_to_target(first, target=77)


def test_episode_metrics_say_how_the_ended_episodes_ended():
    """Over the ended episodes of an update ([steps, envs]): success and Chamfer per object, the other
    endings and each safety rule; a step where no episode ended does not count."""
    import jax.numpy as jnp

    from tactful_jax.agents.ppo import episode_metrics

    done = jnp.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])  # 4 episodes end: targets 0, 1, 0, 1
    m = {"success": jnp.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]),
         "chamfer_m": jnp.array([[0.01, 0.5, -1.0], [0.9, 0.03, 0.05]]),
         "target": jnp.array([[0, 1, 0], [0, 1, 1]]),
         "failure_safety": jnp.array([[0.0, 0.0, 1.0], [1.0, 1.0, 0.0]]),
         "safety_force": jnp.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
         "safety_workspace": jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
         "timeout": jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
         "reward": jnp.ones((2, 3)), "safety_events": jnp.ones((2, 3))}  # fmt: skip
    got = {k: float(v) for k, v in episode_metrics(m, done, ("cube", "cup")).items()}  # no reward, safety_events
    want = {"episodes_ended": 4, "episode_success": 1 / 4, "episode_success/cube": 1 / 2, "episode_success/cup": 0.0,
            "episode_chamfer_m": (0.01 + 0.03 + 0.05) / 3, "episode_chamfer_m/cube": 0.01,
            "episode_chamfer_m/cup": 0.04, "episode_failure_safety": 2 / 4, "episode_timeout": 1 / 4,
            "episode_safety_force": 1 / 4, "episode_safety_workspace": 1 / 4}  # fmt: skip
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-6), k


def test_rollout_metrics_average_every_step_whether_or_not_an_episode_ended():
    """Over all [steps, envs] of an update: the means of the env's per-step terms and the fraction of
    steps that added a tactile point; names the env lacks are left out, not made up."""
    import jax.numpy as jnp

    from tactful_jax.agents.ppo import rollout_metrics

    m = {"r_contact": jnp.array([[0.0, 0.25, 0.0], [0.5, 0.0, 0.0]]),
         "points": jnp.array([[0.0, 32.0, 0.0], [96.0, 32.0, 0.0]]),
         "link_force_max_n": jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]),
         "success": jnp.ones((2, 3))}  # fmt: skip
    got = {k: float(v) for k, v in rollout_metrics(m).items()}
    want = {"rollout_r_contact": 0.75 / 6, "rollout_points": 160 / 6, "rollout_link_force_max_n": 21 / 6,
            "rollout_contact_frac": 2 / 6}  # fmt: skip
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-6), k
    assert rollout_metrics({"success": jnp.ones(3)}) == {}
