"""Actor and critic: transformers over the last k observations (the paper's networks).

Input is the env's flat observation: k observations of `obs_size` values (oldest first), then the
k-long validity mask, then (critic only) `extra_size` privileged values. Each observation is
embedded, gets a learned position embedding, passes `layers` pre-norm transformer blocks
(`heads` heads, invalid history slots masked out of attention), then masked average pooling
over the k slots (adaptive average pooling), then an MLP head. The critic appends an embedding
of the privileged values (the target's noisy pose) before its head.

`make_policy_networks` returns init/apply pairs (Brax style); sizes are config, so CPU smoke
runs use tiny ones. The actor's output is the pre-tanh Gaussian (mean, scale) of a
`NormalTanhDistribution`, so sampled actions lie in (-1, 1).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.training import distribution
from flax import linen as nn
from flax import struct


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Sizes of the actor and critic (the paper: 2 layers, width 512, 4 heads, k = 10)."""

    width: int = 512
    layers: int = 2
    heads: int = 4
    mlp_ratio: int = 2
    """Feed-forward width / width inside a transformer block."""
    head_hidden: tuple[int, ...] = (256,)
    """Hidden layers of the output heads."""
    init_std_param: float = -0.5
    """Initial pre-softplus action std (std = softplus(p) + min_std, as in Brax)."""
    min_std: float = 0.05
    obs_clip: float | None = None
    """Each normalised observation value clipped to +-obs_clip before the networks see it (BC's and PPO's
    `agents.ppo.normalize_observations`; None: not clipped, Brax's default; Stable-Baselines3 clips at 10).
    A value far outside the normaliser's statistics (a taxel the demonstrations rarely touched: hundreds
    to millions of standard deviations) then reads as a bounded one."""
    obs_std_min: float = 1e-6
    """The normaliser's smallest standard deviation (Brax's `std_min_value`, 1e-6 by default): a feature
    its data barely varied is divided by at least this. Every feature of o_t is O(1) by construction
    (positions in [-1, 1], sines and cosines, joint angles over 2 pi, hand joints over their range,
    taxel counts over full scale, Fourier features in [-1, 1]), so a floor such as 0.05 keeps a taxel the
    demonstrations rarely touched from reading as thousands of standard deviations when it fires.
    Measured (README, 09d19dd): at 0.05 BC's validation loss fell by a third (H200, 64 scenes: 0.29 against
    0.43-0.46), yet its actor still failed every scene. On CPU demonstrations one PPO step at lr 1e-4 moved
    it by KL 1.6 where the default's moved by 0.02, and `normalizer_kl` fell only from 1.55 to 0.95-1.36.
    No config raises it."""

    def __post_init__(self):
        if self.width < 1 or self.layers < 0 or self.heads < 1 or self.mlp_ratio < 1:
            raise ValueError(f"bad policy sizes: width {self.width}, layers {self.layers}, heads {self.heads}")
        if self.width % self.heads:
            raise ValueError(f"width ({self.width}) must be divisible by heads ({self.heads})")
        if self.min_std <= 0:
            raise ValueError(f"min_std must be > 0, got {self.min_std}")
        if self.obs_clip is not None and not self.obs_clip > 0:
            raise ValueError(f"obs_clip must be > 0 or None, got {self.obs_clip}")
        if not self.obs_std_min > 0:
            raise ValueError(f"obs_std_min must be > 0, got {self.obs_std_min}")


def split_observation(flat: jax.Array, history: int, obs_size: int):
    """flat [..., k*D + k (+ E)] -> (history [..., k, D], mask [..., k] bool, extra [..., E])."""
    n = history * obs_size
    if flat.shape[-1] < n + history:
        raise ValueError(f"observation has {flat.shape[-1]} values, fewer than k*D + k = {n + history}")
    hist = flat[..., :n].reshape(*flat.shape[:-1], history, obs_size)
    mask = flat[..., n : n + history] > 0.5
    return hist, mask, flat[..., n + history :]


class Block(nn.Module):
    width: int
    heads: int
    mlp_ratio: int

    @nn.compact
    def __call__(self, x, mask):
        att_mask = mask[..., None, None, :]  # [..., 1 (heads), 1 (queries), k (keys)]
        y = nn.LayerNorm()(x)
        y = nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.width)(y, y, mask=att_mask)
        x = x + y
        y = nn.Dense(self.width * self.mlp_ratio)(nn.LayerNorm()(x))
        return x + nn.Dense(self.width)(nn.gelu(y))


class HistoryTransformer(nn.Module):
    """flat observation -> features of size `out` (see module docstring)."""

    config: PolicyConfig
    history: int
    obs_size: int
    out: int

    @nn.compact
    def __call__(self, flat: jax.Array) -> jax.Array:
        c = self.config
        hist, mask, extra = split_observation(flat, self.history, self.obs_size)
        # A history with no valid slot (never produced by the env) would make attention undefined:
        # treat its newest slot as valid.
        mask = mask.at[..., -1].set(mask[..., -1] | ~jnp.any(mask, axis=-1))
        x = nn.Dense(c.width, name="embed")(hist)
        pos = self.param("position", nn.initializers.normal(0.02), (self.history, c.width))
        x = x + pos
        for i in range(c.layers):
            x = Block(c.width, c.heads, c.mlp_ratio, name=f"block_{i}")(x, mask)
        x = nn.LayerNorm(name="norm_out")(x)
        m = mask[..., None].astype(x.dtype)
        pooled = jnp.sum(x * m, axis=-2) / jnp.maximum(jnp.sum(m, axis=-2), 1.0)
        if extra.shape[-1]:
            pooled = jnp.concatenate([pooled, nn.gelu(nn.Dense(c.width, name="extra")(extra))], axis=-1)
        h = pooled
        for j, w in enumerate(c.head_hidden):
            h = nn.gelu(nn.Dense(w, name=f"head_{j}")(h))
        return nn.Dense(self.out, name="head_out", kernel_init=nn.initializers.variance_scaling(0.01, "fan_in",
                        "truncated_normal"))(h)  # fmt: skip


class Actor(nn.Module):
    config: PolicyConfig
    history: int
    obs_size: int
    action_size: int

    @nn.compact
    def __call__(self, flat):
        mean = HistoryTransformer(self.config, self.history, self.obs_size, self.action_size, name="body")(flat)
        std_param = self.param("std_param", nn.initializers.constant(self.config.init_std_param), (self.action_size,))
        return jnp.concatenate([mean, jnp.broadcast_to(std_param, mean.shape)], axis=-1)


@struct.dataclass
class PolicyNetworks:
    actor: nn.Module = struct.field(pytree_node=False)
    critic: nn.Module = struct.field(pytree_node=False)
    dist: distribution.NormalTanhDistribution = struct.field(pytree_node=False)
    policy_obs_size: int = struct.field(pytree_node=False)
    critic_obs_size: int = struct.field(pytree_node=False)

    def init(self, key: jax.Array) -> dict:
        k_a, k_c = jax.random.split(key)
        return {
            "actor": self.actor.init(k_a, jnp.zeros((1, self.policy_obs_size))),
            "critic": self.critic.init(k_c, jnp.zeros((1, self.critic_obs_size))),
        }

    def actor_logits(self, params, obs):
        """[..., 2A]: pre-tanh mean and pre-softplus std (see `dist`)."""
        return self.actor.apply(params["actor"], obs)

    def value(self, params, obs):
        return self.critic.apply(params["critic"], obs)[..., 0]

    def mode(self, params, obs):
        """The deterministic action: tanh of the mean."""
        return jnp.tanh(self.actor_logits(params, obs)[..., : self.actor.action_size])


def make_policy_networks(
    config: PolicyConfig, history: int, obs_size: int, action_size: int, privileged_size: int
) -> PolicyNetworks:
    """Actor over k*D + k values; critic over k*D + k + privileged_size values."""
    actor = Actor(config, history, obs_size, action_size)
    critic = HistoryTransformer(config, history, obs_size, 1)
    dist = distribution.NormalTanhDistribution(event_size=action_size, min_std=config.min_std)
    policy_size = history * obs_size + history
    return PolicyNetworks(actor, critic, dist, policy_size, policy_size + privileged_size)
