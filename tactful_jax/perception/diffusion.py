"""Conditional point-cloud diffusion: cosine schedule, v-prediction loss, DDIM samplers.

Continuous time t in [0, 1]: x_t = alpha_t x_0 + sigma_t eps with alpha_t^2 = cos^2(pi/2 (t+s)/(1+s))
normalised to alpha_0 = 1 (s = 0.008), sigma_t^2 = 1 - alpha_t^2. The network predicts
v = alpha_t eps - sigma_t x_0 (stable at both ends, good for few-step sampling). Sampling is
deterministic DDIM on an even time grid: a few steps inside the RL loop, many for evaluation.

All clouds here are in the *normalised* frame (see `networks.normalise`); `complete` maps back.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tactful_jax.perception.networks import CompletionModel, NetworkConfig, normalise

_S = 0.008


def alpha_sigma(t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Cosine-schedule signal and noise scales at time t in [0, 1]."""
    f = lambda u: jnp.cos(0.5 * jnp.pi * (u + _S) / (1 + _S))  # noqa: E731
    alpha = jnp.clip(f(t) / f(jnp.zeros_like(t)), 0.0, 1.0)
    sigma = jnp.sqrt(jnp.clip(1.0 - alpha**2, 0.0, 1.0))
    return alpha, sigma


def diffusion_loss(
    model: CompletionModel, params, key: jax.Array, partial: jax.Array, mask: jax.Array, target: jax.Array
) -> jax.Array:
    """Mean squared v-prediction error. partial [B, N, 3] and target [B, G, 3], both normalised."""
    k_t, k_eps = jax.random.split(key)
    t = jax.random.uniform(k_t, partial.shape[:1])
    eps = jax.random.normal(k_eps, target.shape)
    alpha, sigma = alpha_sigma(t)
    a, s = alpha[:, None, None], sigma[:, None, None]
    x_t = a * target + s * eps
    v = a * eps - s * target
    v_pred = model.apply(params, partial, mask, x_t, t)
    return jnp.mean((v_pred - v) ** 2)


def ddim_sample(
    model: CompletionModel, params, key: jax.Array, features: jax.Array, num_points: int, steps: int
) -> jax.Array:
    """Deterministic DDIM from pure noise: features [..., C] -> normalised cloud [..., num_points, 3]."""
    x = jax.random.normal(key, (*features.shape[:-1], num_points, 3))
    return ddim_from(model, params, x, features, steps)


def ddim_from(model: CompletionModel, params, x: jax.Array, features: jax.Array, steps: int) -> jax.Array:
    """`steps` deterministic DDIM steps on an even grid from t = 1 down to 0, starting at the noise
    x [..., G, 3]. Differentiable in `params` (the sampler distillation trains through it)."""
    if steps < 1:
        raise ValueError(f"sampler steps must be >= 1, got {steps}")
    batch = features.shape[:-1]
    grid = jnp.linspace(1.0, 0.0, steps + 1)

    def body(x, ts):
        t, s = ts
        a_t, s_t = alpha_sigma(t)
        a_s, s_s = alpha_sigma(s)
        v = model.apply(params, x, jnp.broadcast_to(t, batch), features, method=CompletionModel.denoise)
        x0 = a_t * x - s_t * v
        eps = s_t * x + a_t * v
        return a_s * x0 + s_s * eps, None

    x, _ = jax.lax.scan(body, x, (grid[:-1], grid[1:]))
    return x


def complete(
    config: NetworkConfig,
    params,
    key: jax.Array,
    points: jax.Array,
    mask: jax.Array,
    num_points: int = 1024,
    steps: int = 4,
) -> jax.Array:
    """Shape completion in the world frame: partial [..., N, 3] + mask -> dense [..., num_points, 3].

    An empty partial cloud gives points around the origin of the normalised frame (meaningless):
    callers mask those scenes out (the env does, via the point count).
    """
    model = CompletionModel(config)
    x, centre = normalise(points, mask, config.scale_m)
    features = model.apply(params, x, mask, method=CompletionModel.encode)
    y = ddim_sample(model, params, key, features, num_points, steps)
    return y * config.scale_m + centre[..., None, :]


def embed(
    config: NetworkConfig,
    params,
    points: jax.Array,
    mask: jax.Array,
    workspace_lower: jax.Array,
    workspace_upper: jax.Array,
) -> jax.Array:
    """The policy's c_t (1088): encoder features of the normalised cloud, its centroid in the
    workspace mapped to [-1, 1], and the fraction of the buffer that is filled. Frozen: the RL loss
    never reaches `params` (`stop_gradient`)."""
    model = CompletionModel(config)
    params = jax.lax.stop_gradient(params)
    x, centre = normalise(points, mask, config.scale_m)
    feats = model.apply(params, x, mask, method=CompletionModel.encode)
    lo, hi = jnp.asarray(workspace_lower), jnp.asarray(workspace_upper)
    where = jnp.where(jnp.any(mask, axis=-1, keepdims=True), 2 * (centre - lo) / (hi - lo) - 1, 0.0)
    fill = jnp.mean(mask.astype(jnp.float32), axis=-1, keepdims=True)
    return jnp.concatenate([feats, where, fill], axis=-1)
