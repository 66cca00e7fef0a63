"""Behaviour cloning: regress expert actions with the PPO actor and its observation normaliser.

The paper's L_BC (MSE between the actor's deterministic action tanh(mean) and the expert's).
The same `make_policy_networks` factory and the same running-statistics normaliser (over the
privileged observation, whose prefix is the policy's) as PPO, so `BCResult.params["actor"]` and
`BCResult.normalizer` initialise the PPO actor directly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics
from flax import struct

from tactful_jax.agents import losses
from tactful_jax.agents.ppo import init_normalizer
from tactful_jax.networks import PolicyConfig, PolicyNetworks


@dataclasses.dataclass(frozen=True)
class BCConfig:
    policy: PolicyConfig = PolicyConfig()
    epochs: int = 20
    batch_size: int = 256
    learning_rate: float = 3e-4
    weight_decay: float = 1e-4
    validation_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1 or not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError("epochs and batch_size must be >= 1, validation_fraction in [0, 1)")


@struct.dataclass
class BCResult:
    params: dict  # {"actor": ..., "critic": ...} (critic untouched, freshly initialised)
    normalizer: running_statistics.RunningStatisticsState
    train_loss: jax.Array  # [epochs]
    val_loss: jax.Array  # [epochs]


def fit_normalizer(obs: jax.Array) -> running_statistics.RunningStatisticsState:
    """Running statistics of a dataset [N, P] (the normaliser PPO continues to update)."""
    return running_statistics.update(init_normalizer(obs.shape[-1]), obs)


def train_bc(networks: PolicyNetworks, obs: jax.Array, actions: jax.Array, config: BCConfig) -> BCResult:
    """Fit the actor to (privileged obs [N, P], expert actions [N, A]) with minibatch AdamW."""
    if obs.ndim != 2 or actions.ndim != 2 or obs.shape[0] != actions.shape[0]:
        raise ValueError(f"BC wants obs [N, P] and actions [N, A] with the same N, got {obs.shape}, {actions.shape}")
    if obs.shape[1] != networks.critic_obs_size or actions.shape[1] != networks.actor.action_size:
        raise ValueError(
            f"BC data sizes {obs.shape[1]}, {actions.shape[1]} do not match the networks "
            f"({networks.critic_obs_size} privileged obs, {networks.actor.action_size} actions)"
        )
    if jnp.max(jnp.abs(actions)) > 1.0:
        raise ValueError("expert actions must lie in [-1, 1] (the env's action range)")
    key = jax.random.PRNGKey(config.seed)
    k_split, k_init, k_train = jax.random.split(key, 3)
    n = obs.shape[0]
    n_val = int(n * config.validation_fraction)
    perm = jax.random.permutation(k_split, n)
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    n_train = train_idx.shape[0]
    batch = min(config.batch_size, n_train)
    steps_per_epoch = max(n_train // batch, 1)
    normalizer = fit_normalizer(obs[train_idx])
    n_policy = networks.policy_obs_size
    params = networks.init(k_init)
    opt = optax.adamw(
        optax.cosine_decay_schedule(config.learning_rate, config.epochs * steps_per_epoch),
        weight_decay=config.weight_decay,
    )
    opt_state = opt.init(params["actor"])

    def predict(actor, o):
        return networks.mode({"actor": actor}, running_statistics.normalize(o, normalizer)[..., :n_policy])

    def loss(actor, o, a):
        return losses.bc_loss(predict(actor, o), a)

    @jax.jit
    def epoch(carry, k):
        actor, opt_state = carry
        idx = train_idx[jax.random.permutation(k, n_train)[: steps_per_epoch * batch]].reshape(steps_per_epoch, batch)

        def step(c, i):
            actor, s = c
            value, g = jax.value_and_grad(loss)(actor, obs[i], actions[i])
            u, s = opt.update(g, s, actor)
            return (optax.apply_updates(actor, u), s), value

        (actor, opt_state), values = jax.lax.scan(step, (actor, opt_state), idx)
        val = loss(actor, obs[val_idx], actions[val_idx]) if n_val else jnp.mean(values)
        return (actor, opt_state), (jnp.mean(values), val)

    actor = params["actor"]
    train_losses, val_losses = [], []
    for k in jax.random.split(k_train, config.epochs):
        (actor, opt_state), (tl, vl) = epoch((actor, opt_state), k)
        train_losses.append(tl)
        val_losses.append(vl)
    return BCResult({**params, "actor": actor}, normalizer, jnp.stack(train_losses), jnp.stack(val_losses))
