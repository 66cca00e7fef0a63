"""PPO with an asymmetric transformer critic, built from small jitted pieces (purejaxrl style).

`make_ppo(env, config)` returns a `PPO` with `init(key) -> PPOState` and `update(state) ->
(state, metrics)`: one jitted function that rolls the batched env for `unroll_length` steps,
computes GAE with the critic (which sees the privileged observation), runs `epochs` x
`num_minibatches` clipped-surrogate steps, then updates the observation normaliser with the
rollout's observations. The losses see the observations normalised as the policy saw them when
it acted (rsl_rl stores them so), so the ratio's denominator is the rollout's own log-probability
and the first ratio is 1 up to rounding. (Normalising them afresh under the updated normaliser moves the
policy by the normaliser's change: the rollout's samples can land in the far tails of the policy
being trained, where a tiny step makes a huge ratio. `normalizer_kl` logs how far the normaliser's
update moves the rollout's policy on its own samples.) `obs_abs_max`: the largest normalised policy
observation the rollout's policy saw. The steps take a linearly
decaying learning rate (to 0 at update `total_updates`, a runtime input of the program: a run
resumed with a larger `total_updates` runs the same compiled update). KL early stop: before
each minibatch step the approximate KL between the rollout policy and the current one is
measured on that minibatch; once above `target_kl`, that and all later steps of the update are
skipped (masked, so the function stays one graph). `lr_schedule="adaptive"` instead: the rate
follows that KL (rsl_rl's rule, `adapt_learning_rate`) from each update's second step on (at
its first the policy is still the rollout's, its KL 0 up to rounding) and no step is skipped. Each update logs
`learning_rate` (the mean over its minibatch steps).

`PPOState` holds everything needed for an exact resume (params, optimiser, normaliser, env
state, key, counters); checkpointing is the caller's (the CLI's) job.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.wrappers import training as brax_training
from brax.training.acme import running_statistics, specs
from flax import struct

from tactful_jax import sim
from tactful_jax.agents import losses
from tactful_jax.envs.bin_search import SAFETY_RULES
from tactful_jax.networks import PolicyConfig, PolicyNetworks, make_policy_networks

LR_SCHEDULES = ("linear", "adaptive")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (the paper's: clip 0.2, gamma 0.99, lr 1e-3 linear decay, KL 0.016)."""

    policy: PolicyConfig = PolicyConfig()
    num_envs: int = 4096
    unroll_length: int = 16
    num_minibatches: int = 32
    epochs: int = 4
    total_updates: int = 500
    learning_rate: float = 1e-3
    clip: float = 0.2
    discount: float = 0.99
    gae_lambda: float = 0.95
    entropy_cost: float = 1e-3
    value_cost: float = 0.5
    target_kl: float = 0.016
    lr_schedule: str = "linear"
    """"linear": `learning_rate` decaying linearly to 0 (the paper's; KL early stop at `target_kl`). "adaptive":
    rsl_rl's KL-adaptive rate (mjlab's default), no early stop: before each minibatch step the rate, starting at
    `learning_rate`, is divided by 1.5 where the approximate KL exceeds 2 x `target_kl` and multiplied by 1.5 where
    it is below `target_kl` / 2, within [`lr_min`, `lr_max`]; it lives in the optimiser state (checkpointed)."""
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    max_grad_norm: float = 0.5
    normalize_observations: bool = True
    update_normalizer: bool = True
    """False: the normaliser PPO starts from is kept (a warm start's, e.g. BC's: the statistics of the
    demonstrations its actor was fit under, so no update moves that actor by the normaliser's change,
    logged as `normalizer_kl`; a fresh run's is the identity, mean 0 and std 1, so `tactful train` refuses
    False without --bc, and `tactful ablate` trains RL w/o BC with True)."""
    episode_length: int | None = None
    """Steps before the training wrapper truncates an episode (None: the env's own horizon)."""
    stagger_starts: bool = False
    """rsl_rl's `init_at_random_ep_len`: each scene's first episode is cut (a truncation, as the wrapper's
    time-outs are) after a uniform random 1..L of its steps (L the episode length), so the scenes run out of phase
    from the start. Without it every scene starts together, and an update's rollout holds the same 16
    steps of each scene's episode (a 2000-step horizon takes 125 updates to pass once) until failures
    spread them. The cut episodes stay out of the `episode_*` metrics (`episodes_cut` counts them)."""
    critic_warmup_updates: int = 0
    """The first this many updates of a run fit the critic alone: the actor's loss terms (policy and
    entropy) are off, so its parameters stay as they started (a BC warm start's), and the adaptive
    rate is held at its value (no actor KL to follow; the linear schedule goes on). A warm-started
    actor otherwise meets a fresh critic's advantages. Counted by `PPOState.update`, so a resumed run
    goes on where it was. The normaliser still updates (moving the policy by `normalizer_kl`) unless
    `update_normalizer` is False."""
    seed: int = 0

    def __post_init__(self):
        if (self.num_envs * self.unroll_length) % self.num_minibatches:
            raise ValueError(
                f"num_envs * unroll_length ({self.num_envs * self.unroll_length}) must be divisible by "
                f"num_minibatches ({self.num_minibatches})"
            )
        if min(self.num_envs, self.unroll_length, self.num_minibatches, self.epochs, self.total_updates) < 1:
            raise ValueError("num_envs, unroll_length, num_minibatches, epochs and total_updates must be >= 1")
        if isinstance(self.critic_warmup_updates, bool) or not isinstance(self.critic_warmup_updates, int) or \
                self.critic_warmup_updates < 0:  # fmt: skip
            raise ValueError(f"critic_warmup_updates must be an int >= 0, got {self.critic_warmup_updates!r}")
        if not (0 < self.discount <= 1 and 0 <= self.gae_lambda <= 1 and self.clip > 0 and self.target_kl > 0):
            raise ValueError("need 0 < discount <= 1, 0 <= gae_lambda <= 1, clip > 0, target_kl > 0")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"unknown lr_schedule {self.lr_schedule!r} (one of {', '.join(LR_SCHEDULES)})")
        if self.lr_schedule == "adaptive" and not 0 < self.lr_min <= self.learning_rate <= self.lr_max:
            raise ValueError(f"the adaptive schedule needs 0 < lr_min <= learning_rate <= lr_max, got {self.lr_min}, "
                             f"{self.learning_rate}, {self.lr_max}")  # fmt: skip


@struct.dataclass
class Transition:
    """One rollout step, [T, B, ...] once stacked."""

    obs: jax.Array  # privileged observation (the policy's is its prefix)
    raw_action: jax.Array  # pre-tanh sample
    log_prob: jax.Array
    reward: jax.Array
    termination: jax.Array
    truncation: jax.Array
    counted: jax.Array  # an episode ended here that the episode metrics count (not one cut by stagger_starts)
    metrics: dict


@struct.dataclass
class PPOState:
    params: dict
    opt_state: optax.OptState
    normalizer: running_statistics.RunningStatisticsState
    env_state: object
    key: jax.Array
    update: jax.Array  # [] int32 updates done
    env_steps: jax.Array  # [] float32 env steps taken (float: 4096 x many updates overflows int32)


@dataclasses.dataclass(frozen=True)
class PPO:
    """Static pieces (env, networks, config) and the jitted update."""

    config: PPOConfig
    env: object
    networks: PolicyNetworks
    optimizer: optax.GradientTransformation
    """The optimiser at `config.total_updates` (its state's structure is the same at any run length)."""
    init: object
    update: object
    """state -> (state, metrics): `update_until` at `config.total_updates`."""
    update_until: object
    """(state, total_updates int32 []) -> (state, metrics): the jitted update with the learning rate decaying
    linearly to 0 at update `total_updates`, which is traced, not baked in: every run length is one program
    (a resumed run that trains longer finds it compiled, in memory or in the persistent cache)."""
    policy_obs: object
    """(normalizer, privileged obs [.., P]) -> normalised policy obs [.., k*D + k]."""


def learning_rate(config: PPOConfig, total_updates: int | jax.Array | None = None):
    """count -> learning rate: `config.learning_rate` decaying linearly to 0 over `total_updates` (default
    `config.total_updates`) x epochs x minibatches optimiser steps, then 0 (optax's `linear_schedule`, with a
    length that may be traced). The count is of the steps taken: KL-stopped steps do not advance it, so
    a run that stops early ends above 0 (its logged `learning_rate` says where)."""
    total = config.total_updates if total_updates is None else total_updates
    steps = jnp.asarray(total, jnp.int32) * (config.epochs * config.num_minibatches)

    def schedule(count):
        return config.learning_rate * (1.0 - jnp.clip(count, 0, steps) / steps)

    return schedule


def make_optimizer(config: PPOConfig, total_updates: int | jax.Array | None = None) -> optax.GradientTransformation:
    if config.lr_schedule == "adaptive":  # the rate a hyper-parameter in the state, set by `minibatch_step`
        adam = optax.inject_hyperparams(optax.adam)(learning_rate=config.learning_rate)
    else:
        adam = optax.adam(learning_rate(config, total_updates))
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), adam)


def adapt_learning_rate(lr: jax.Array, kl: jax.Array, config: PPOConfig) -> jax.Array:
    """rsl_rl's KL-adaptive rule: lr / 1.5 (not below `lr_min`) where kl > 2 target_kl, lr x 1.5 (not above
    `lr_max`) where 0 < kl < target_kl / 2, else lr (a NaN KL too)."""
    lr = jnp.where(kl > 2.0 * config.target_kl, jnp.maximum(lr / 1.5, config.lr_min), lr)
    return jnp.where((kl > 0.0) & (kl < config.target_kl / 2.0), jnp.minimum(lr * 1.5, config.lr_max), lr)


def current_learning_rate(config: PPOConfig, opt_state, total_updates: int | jax.Array | None = None) -> jax.Array:
    """The rate the optimiser's next step takes (`make_optimizer`'s state)."""
    adam = opt_state[1]
    if config.lr_schedule == "adaptive":
        return adam.hyperparams["learning_rate"]
    return learning_rate(config, total_updates)(adam[1].count)


def init_normalizer(size: int) -> running_statistics.RunningStatisticsState:
    return running_statistics.init_state(specs.Array((size,), jnp.dtype("float32")))


def add_to_normalizer(
    normalizer: running_statistics.RunningStatisticsState,
    batch: jax.Array,
    policy: PolicyConfig,
    weights: jax.Array | None = None,
) -> running_statistics.RunningStatisticsState:
    """Brax's running statistics with `batch` [N, D] (rows weighted by `weights` [N], if given) added,
    each standard deviation at least `PolicyConfig.obs_std_min`: BC's and PPO's normaliser update."""
    return running_statistics.update(normalizer, batch, weights=weights, std_min_value=policy.obs_std_min)


def normalize_observations(obs: jax.Array, normalizer: running_statistics.RunningStatisticsState,
                           clip: float | None = None) -> jax.Array:  # fmt: skip
    """Brax's running-statistics normalisation, each value then clipped to +-clip (None: not clipped;
    `PolicyConfig.obs_clip`): what BC's and PPO's networks see."""
    return running_statistics.normalize(obs, normalizer, max_abs_value=clip)


def _masked_mean(values: jax.Array, weight: jax.Array) -> jax.Array:
    """Mean of `values` where `weight` is 1; NaN where it is nowhere."""
    n = jnp.sum(weight)
    return jnp.where(n > 0, jnp.sum(values * weight) / jnp.maximum(n, 1), jnp.nan)


ENDINGS = ("failure_misidentified", "failure_safety", "timeout", "unstable", *(f"safety_{r}" for r in SAFETY_RULES))
"""The env metrics (where it has them) that say how an episode ended besides `success` (and which safety
rule a stop broke), logged as `episode_<name>`: the fraction of the update's ended episodes."""


def episode_metrics(env_metrics: dict, done: jax.Array, target_names: tuple[str, ...] = ()) -> dict:
    """An update's `episode_*` metrics, over the steps where an episode ended (`done`, any shape the
    env metrics share): success, Chamfer (over the episodes that ended with a reconstruction: the env
    writes -1 without one) and, per target object too, when the env names its targets (metric `target`);
    how the others ended (ENDINGS). NaN where no episode ended. `episodes_ended`: how many ended (the
    weight of these means when they are pooled over updates: `minutes_to_target`)."""
    out = {"episodes_ended": jnp.sum(done)}
    for name in ("success", "chamfer_m"):
        if name in env_metrics:
            v = env_metrics[name]
            ended = done * (v >= 0) if name == "chamfer_m" else done
            out[f"episode_{name}"] = _masked_mean(v, ended)
            for i, obj in enumerate(target_names if "target" in env_metrics else ()):
                out[f"episode_{name}/{obj}"] = _masked_mean(v, ended * (env_metrics["target"] == i))
    for name in [k for k in ENDINGS if k in env_metrics]:
        out[f"episode_{name}"] = _masked_mean(env_metrics[name], done)
    return out


ROLLOUT = ("r_contact", "r_explore", "r_recon", "points", "voxels_visited", "link_force_max_n", "guard_changed")
"""The env metrics (where it has them) an update averages over every step of its rollout, logged as
`rollout_<name>`: what the policy does while it acts, before (and whether or not) an episode ends."""


def rollout_metrics(env_metrics: dict) -> dict:
    """An update's `rollout_*` metrics: the means of ROLLOUT over all its steps and scenes, and
    `rollout_contact_frac`, the fraction of steps that added a new tactile point (r_contact > 0, unweighted:
    the reward pair may leave the contact term out). Its episode metrics count only the episodes that end
    inside the update, none in a long episode's first updates (a 1000-step horizon over 16-step unrolls)."""
    out = {f"rollout_{name}": jnp.mean(env_metrics[name]) for name in ROLLOUT if name in env_metrics}
    if "r_contact" in env_metrics:
        out["rollout_contact_frac"] = jnp.mean((env_metrics["r_contact"] > 0).astype(jnp.float32))
    return out


def minutes_to_target(records: list[dict], target: float, window: int = 100) -> dict:
    """When a training's own episodes first reached `target` success, from its `metrics.jsonl`
    records (`tactful train`: `episode_success`, `episodes_ended`, `train_s` each update; a resumed
    run's records appended, and records replaced where a run went on from an earlier checkpoint).

    After each update, the success of the newest whole updates whose ended episodes number at least
    `window` (their means weighted by `episodes_ended`). These episodes are the training's, with
    sampled actions. Returns {"update", "minutes" (`train_s` / 60 there: the wall time of the
    training commands up to that update, compiles and restarts included), "success" (the trailing
    success there), "best" and "best_update" (the highest trailing success and where it was),
    "updates" and "minutes_total" (of the whole run)}; "update", "minutes" and "success" are None
    when the target was not reached, "best" None when fewer than `window` episodes ended."""
    if not 0.0 < target <= 1.0 or window < 1:
        raise ValueError(f"target must be in (0, 1] and window >= 1, got {target}, {window}")
    lineage: dict[int, dict] = {}
    for r in records:  # a record for an update already logged: the run went on from an earlier checkpoint
        for u in [u for u in lineage if u >= r["update"]]:
            del lineage[u]
        lineage[r["update"]] = r
    rows = [lineage[u] for u in sorted(lineage)]
    if not rows or any("episodes_ended" not in r or "train_s" not in r for r in rows):
        raise ValueError("the records need episodes_ended and train_s each update (a run of `tactful train`)")
    n = np.array([r["episodes_ended"] for r in rows], float)
    wins = np.where(n > 0, np.nan_to_num(np.array([r.get("episode_success", np.nan) for r in rows], float)), 0.0) * n
    cn, cw = np.concatenate([[0.0], np.cumsum(n)]), np.concatenate([[0.0], np.cumsum(wins)])
    out = {"update": None, "minutes": None, "success": None, "best": None, "best_update": None,
           "updates": rows[-1]["update"], "minutes_total": rows[-1]["train_s"] / 60}  # fmt: skip
    for i, r in enumerate(rows, start=1):
        j = np.searchsorted(cn, cn[i] - window, side="right") - 1  # the latest start with >= window episodes
        if j < 0:
            continue
        rate = (cw[i] - cw[j]) / (cn[i] - cn[j])
        if out["best"] is None or rate > out["best"]:
            out["best"], out["best_update"] = float(rate), r["update"]
        if out["update"] is None and rate >= target:
            out["update"], out["minutes"], out["success"] = r["update"], r["train_s"] / 60, float(rate)
    return out


def make_ppo(
    env,
    config: PPOConfig,
    history: int,
    obs_size: int,
    init_params: dict | None = None,
    init_normalizer_state: running_statistics.RunningStatisticsState | None = None,
    mesh=None,
) -> PPO:
    """PPO for a Brax env whose obs is {"state", "privileged_state"} in the history layout.
    `init_params` (e.g. {"actor": BC actor}) and `init_normalizer_state` (BC's) warm-start it.
    `mesh` (`agents.sharding.data_mesh()`): shard the scenes over its devices (data parallel)."""
    sim.check_batch(getattr(env, "scene", None), config.num_envs)
    target_names = tuple(getattr(env, "target_names", ()))
    networks = make_policy_networks(
        config.policy, history, obs_size, env.action_size,
        env.observation_size["privileged_state"][0] - env.observation_size["state"][0],
    )  # fmt: skip
    optimizer = make_optimizer(config)
    episode_length = config.episode_length or getattr(getattr(env, "config", None), "horizon", 1000)
    train_env = brax_training.wrap(env, episode_length=episode_length)
    n_policy = networks.policy_obs_size

    def normalise(normalizer, obs):
        if not config.normalize_observations:
            return obs
        return normalize_observations(obs, normalizer, config.policy.obs_clip)

    def policy_obs(normalizer, priv):
        return normalise(normalizer, priv)[..., :n_policy]

    def init(key: jax.Array) -> PPOState:
        k_params, k_env, k_next = jax.random.split(key, 3)
        params = networks.init(k_params)
        if init_params is not None:  # e.g. the BC actor
            params = {**params, **init_params}
        env_state = train_env.reset(jax.random.split(k_env, config.num_envs))
        if config.stagger_starts:  # the wrapper's step count set ahead: a first episode of L - t0 steps
            t0 = jax.random.randint(jax.random.fold_in(k_env, 1), (config.num_envs,), 0, episode_length)
            steps = env_state.info["steps"]
            env_state = env_state.replace(info={**env_state.info, "steps": t0.astype(steps.dtype),
                                                "stagger_cut": (t0 > 0).astype(jnp.float32)})  # fmt: skip
        state = PPOState(
            params=params,
            opt_state=optimizer.init(params),
            normalizer=init_normalizer_state or init_normalizer(networks.critic_obs_size),
            env_state=env_state,
            key=k_next,
            update=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.float32),
        )
        # No weak types (Brax's normaliser has a weak `std_eps`): a state restored from a checkpoint has none,
        # and a fresh run's update must be the same program as the resumed run's (the persistent cache's key)
        return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.asarray(x).dtype), state)

    def rollout(params, normalizer, env_state, key):
        def one(carry, k):
            s = carry
            priv = s.obs["privileged_state"]
            logits = networks.actor_logits(params, policy_obs(normalizer, priv))
            raw = networks.dist.sample_no_postprocessing(logits, k)
            log_prob = networks.dist.log_prob(logits, raw)
            nxt = train_env.step(s, networks.dist.postprocess(raw))
            trunc = nxt.info["truncation"]
            counted = nxt.done
            if config.stagger_starts:  # a cut first episode ends uncounted; the scene's later ones count
                cut = s.info["stagger_cut"]
                counted = nxt.done * (1 - cut)
                nxt = nxt.replace(info={**nxt.info, "stagger_cut": cut * (1 - nxt.done)})
            t = Transition(priv, raw, log_prob, nxt.reward, nxt.done * (1 - trunc), trunc, counted, nxt.metrics)
            return nxt, t

        return jax.lax.scan(one, env_state, jax.random.split(key, config.unroll_length))

    def loss_fn(params, normalizer, batch, key, actor_on):
        obs, raw, old_log_prob, adv, targets = batch
        logits = networks.actor_logits(params, policy_obs(normalizer, obs))
        log_prob = networks.dist.log_prob(logits, raw)
        values = networks.value(params, normalise(normalizer, obs))
        adv = (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)
        pg = losses.ppo_policy_loss(log_prob, old_log_prob, adv, config.clip)
        vl = losses.value_loss(values, targets)
        entropy = jnp.mean(networks.dist.entropy(logits, key))
        total = actor_on * (pg - config.entropy_cost * entropy) + config.value_cost * vl
        return total, {"policy_loss": pg, "value_loss": vl, "entropy": entropy}

    def make_minibatch_step(normalizer, optimizer, total_updates, actor_on):
        def minibatch_step(carry, xs):
            params, opt_state, stopped, first = carry
            batch, key = xs
            obs, raw, old_log_prob = batch[0], batch[1], batch[2]
            logits = networks.actor_logits(params, policy_obs(normalizer, obs))
            kl = losses.approx_kl(networks.dist.log_prob(logits, raw), old_log_prob)
            if config.lr_schedule == "adaptive":  # the rate follows the KL; every step is taken
                clip_state, adam = opt_state
                # not at the update's first step: the policy is still the rollout's, its KL 0 up to rounding
                lr = adam.hyperparams["learning_rate"]
                lr = jnp.where(first | (actor_on == 0), lr, adapt_learning_rate(lr, kl, config))
                opt_state = (clip_state, adam._replace(hyperparams={**adam.hyperparams, "learning_rate": lr}))
            else:
                stopped = stopped | (kl > config.target_kl)
            lr = current_learning_rate(config, opt_state, total_updates)
            (_, info), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, normalizer, batch, key, actor_on)
            updates, new_opt = optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(stopped, b, a), new, old)  # noqa: E731
            info = {**info, "approx_kl": kl, "applied": 1.0 - stopped.astype(jnp.float32), "learning_rate": lr}
            return (keep(new_params, params), keep(new_opt, opt_state), stopped, jnp.zeros((), bool)), info

        return minibatch_step

    def update(state: PPOState, total_updates: jax.Array):
        k_roll, k_epochs, k_next = jax.random.split(state.key, 3)
        env_state, tr = rollout(state.params, state.normalizer, state.env_state, k_roll)
        # the losses under the rollout's normaliser; the old log-probs the rollout's own (first ratio 1 up to rounding)
        normalizer = state.normalizer
        actor_on = (state.update >= config.critic_warmup_updates).astype(jnp.float32)  # 0: the critic's warm-up
        minibatch_step = make_minibatch_step(normalizer, make_optimizer(config, total_updates), total_updates, actor_on)
        values = networks.value(state.params, normalise(normalizer, tr.obs))
        bootstrap = networks.value(state.params, normalise(normalizer, env_state.obs["privileged_state"]))
        targets, adv = losses.gae(tr.reward, values, bootstrap, tr.termination, tr.truncation,
                                  config.discount, config.gae_lambda)  # fmt: skip
        flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
        data = (flat(tr.obs), flat(tr.raw_action), flat(tr.log_prob), flat(adv), flat(targets))
        n = data[0].shape[0]

        def epoch(carry, k):
            k_perm, k_mb = jax.random.split(k)
            perm = jax.random.permutation(k_perm, n)
            shuffled = jax.tree.map(lambda x: x[perm].reshape(config.num_minibatches, -1, *x.shape[1:]), data)
            carry, info = jax.lax.scan(
                minibatch_step, carry, (shuffled, jax.random.split(k_mb, config.num_minibatches))
            )
            return carry, info

        (params, opt_state, stopped, _), info = jax.lax.scan(
            epoch,
            (state.params, state.opt_state, jnp.zeros((), bool), jnp.ones((), bool)),
            jax.random.split(k_epochs, config.epochs),
        )
        done = tr.termination + tr.truncation
        metrics = {k: jnp.mean(v) for k, v in info.items()}
        metrics["obs_abs_max"] = jnp.max(jnp.abs(policy_obs(state.normalizer, tr.obs)))
        if config.normalize_observations and config.update_normalizer:  # the next rollout's, and how far it moves it
            normalizer = add_to_normalizer(normalizer, tr.obs.reshape(-1, tr.obs.shape[-1]), config.policy)
            logits = networks.actor_logits(state.params, policy_obs(normalizer, tr.obs))
            metrics["normalizer_kl"] = losses.approx_kl(networks.dist.log_prob(logits, tr.raw_action), tr.log_prob)
        metrics["early_stopped"] = stopped.astype(jnp.float32)
        metrics["actor_trained"] = actor_on
        metrics["reward_per_step"] = jnp.mean(tr.reward)
        metrics["episodes_done"] = jnp.sum(done)
        metrics.update(episode_metrics(tr.metrics, tr.counted, target_names))
        if config.stagger_starts:
            metrics["episodes_cut"] = jnp.sum(done - tr.counted)
        metrics.update(rollout_metrics(tr.metrics))
        new = PPOState(params, opt_state, normalizer, env_state, k_next, state.update + 1,
                       state.env_steps + config.num_envs * config.unroll_length)  # fmt: skip
        return new, metrics

    def at_config_length(update_until):
        total = jnp.int32(config.total_updates)
        return lambda state: update_until(state, total)

    if mesh is None:
        # committed to the device, like a state restored from a checkpoint: the update's program is the same
        # for both (uncommitted arguments lower without sharding annotations)
        init_on_device = jax.jit(init, out_shardings=jax.sharding.SingleDeviceSharding(jax.devices()[0]))
        until = jax.jit(update)
        return PPO(config, env, networks, optimizer, init_on_device, at_config_length(until), until, policy_obs)
    from tactful_jax.agents import sharding

    sharding.check_divisible(config.num_envs, mesh)
    abstract = jax.eval_shape(init, jax.random.PRNGKey(0))
    state_sharding = jax.tree.map(lambda _: sharding.replicated(mesh), abstract).replace(
        env_state=sharding.batch_shardings(abstract.env_state, config.num_envs, mesh)  # only the scenes are split
    )
    sharded_init = jax.jit(init, out_shardings=state_sharding)
    sharded_update = jax.jit(update, in_shardings=(state_sharding, sharding.replicated(mesh)),
                             out_shardings=(state_sharding, sharding.replicated(mesh)))  # fmt: skip
    return PPO(config, env, networks, optimizer, sharded_init, at_config_length(sharded_update), sharded_update,
               policy_obs)  # fmt: skip
