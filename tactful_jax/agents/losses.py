"""Pure losses with shapes in their docstrings: GAE, PPO (clipped surrogate, value, entropy), BC."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(
    rewards: jax.Array,
    values: jax.Array,
    bootstrap_value: jax.Array,
    termination: jax.Array,
    truncation: jax.Array,
    discount: float = 0.99,
    lambda_: float = 0.95,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over a rollout. All [T, B] except bootstrap_value [B].

    delta_t = r_t + gamma (1 - term_t) V_{t+1} - V_t, with V_{T} = bootstrap_value;
    A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}, done = term | trunc. A truncated step
    (time-out, auto-reset) has no true next value in the rollout: its delta is set to 0 (as Brax
    does), so time-outs neither reward nor punish. Returns (value targets A + V, advantages A).
    """
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    not_trunc = 1.0 - truncation
    deltas = (rewards + discount * (1.0 - termination) * next_values - values) * not_trunc
    done = jnp.maximum(termination, truncation)

    def body(acc, x):
        delta, d = x
        acc = delta + discount * lambda_ * (1.0 - d) * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(bootstrap_value), (deltas, done), reverse=True)
    return adv + values, adv


def ppo_policy_loss(log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array, clip: float = 0.2):
    """Clipped surrogate (to minimise): -mean(min(rho A, clip(rho, 1-eps, 1+eps) A)). [N] each."""
    rho = jnp.exp(log_prob - old_log_prob)
    surrogate = jnp.minimum(rho * advantages, jnp.clip(rho, 1.0 - clip, 1.0 + clip) * advantages)
    return -jnp.mean(surrogate)


def value_loss(values: jax.Array, targets: jax.Array) -> jax.Array:
    """0.5 mean (V - target)^2. [N] each."""
    return 0.5 * jnp.mean((values - targets) ** 2)


def approx_kl(log_prob: jax.Array, old_log_prob: jax.Array) -> jax.Array:
    """Estimate of KL(old || new) from samples of the old policy: mean((rho - 1) - log rho)."""
    log_rho = log_prob - old_log_prob
    return jnp.mean(jnp.expm1(log_rho) - log_rho)


def bc_loss(predicted: jax.Array, expert: jax.Array) -> jax.Array:
    """The paper's L_BC = 1/N sum_i ||a_pred - a_expert||^2. [N, A] each."""
    return jnp.mean(jnp.sum((predicted - expert) ** 2, axis=-1))
