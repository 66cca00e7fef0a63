"""Point-cloud networks (Flax linen): the c_t encoder and the completion denoiser.

Clouds are normalised before either network sees them: centred on the masked centroid of the
partial cloud and divided by a fixed `scale_m` (library objects are all 5-15 cm; a fixed scale
keeps absolute size, which identification needs). The completion is mapped back the same way,
so objects anywhere in the bin work.

Encoder (PointNet-style, permutation invariant, masked): a shared per-point MLP, then a masked
max over points (1024) and a masked mean of the first layer's features (60). The 1088-value
c_t appends the cloud's centroid in the workspace box mapped to [-1, 1] (3) and the fill
fraction of the cloud (1), so the policy also knows *where* the touched surface is and how much
of it there is.

Denoiser: a per-point residual MLP whose blocks are modulated (FiLM) by the condition (encoder
features + diffusion time) and by a max-pooled summary of the noisy set itself, so points talk
to each other at linear cost (a 4096-scene batch of 1024-point sets must run in the RL loop).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import linen as nn

EMBED_SIZE = 1088
GLOBAL_SIZE = 1024
LOCAL_SIZE = 60


DENOISER_DTYPES = ("float32", "bfloat16")


def check_denoiser_dtype(dtype: str) -> None:
    if dtype not in DENOISER_DTYPES:
        raise ValueError(f"denoiser_dtype must be one of {DENOISER_DTYPES}, got {dtype!r}")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the perception networks (tiny for CPU tests, larger for the GPU)."""

    encoder_widths: tuple[int, ...] = (64, 128, 256)
    """Per-point MLP widths before the 1024-wide global layer."""
    denoiser_width: int = 256
    denoiser_blocks: int = 4
    time_features: int = 64
    scale_m: float = 0.1
    """Normalisation scale (metres per unit)."""
    denoiser_dtype: str = "float32"
    """Compute dtype of the denoiser's dense layers ("float32" or "bfloat16"; parameters stay
    float32, so one set of weights serves both). The denoiser runs on every completed point at
    every sampler step: at 4096 scenes x 1024 points it is memory-bound, and bfloat16 halves the
    traffic. Normalised coordinates are O(1), so bfloat16's 8-bit mantissa costs ~0.4 mm."""

    def __post_init__(self):
        check_denoiser_dtype(self.denoiser_dtype)
        if not self.encoder_widths or min(self.encoder_widths) < 1:
            raise ValueError(f"encoder_widths must be non-empty positive ints, got {self.encoder_widths}")
        if self.denoiser_width < 1 or self.denoiser_blocks < 1 or self.time_features < 2 or self.scale_m <= 0:
            raise ValueError("denoiser_width, denoiser_blocks >= 1, time_features >= 2 and scale_m > 0 required")


def masked_centroid(points: jax.Array, mask: jax.Array) -> jax.Array:
    """[..., N, 3], [..., N] -> [..., 3]; the origin for an empty cloud."""
    m = mask[..., None].astype(points.dtype)
    return jnp.sum(points * m, axis=-2) / jnp.maximum(jnp.sum(m, axis=-2), 1.0)


def normalise(points: jax.Array, mask: jax.Array, scale_m: float):
    """World -> normalised frame. Returns (normalised points, zeroed where masked; centre [..., 3])."""
    centre = masked_centroid(points, mask)
    x = (points - centre[..., None, :]) / scale_m
    return jnp.where(mask[..., None], x, 0.0), centre


class PointEncoder(nn.Module):
    """Masked PointNet: normalised cloud [..., N, 3] -> features [..., GLOBAL_SIZE + LOCAL_SIZE]."""

    widths: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        m = mask[..., None]
        h = x
        first = None
        for i, w in enumerate(self.widths):
            h = nn.gelu(nn.LayerNorm(name=f"norm_{i}")(nn.Dense(w, name=f"dense_{i}")(h)))
            if first is None:
                first = h
        h = nn.Dense(GLOBAL_SIZE, name="global")(h)
        glob = jnp.max(jnp.where(m, h, -jnp.inf), axis=-2)
        glob = jnp.where(jnp.any(mask, axis=-1, keepdims=True), glob, 0.0)
        local = nn.Dense(LOCAL_SIZE, name="local")(first)
        local = jnp.sum(jnp.where(m, local, 0.0), axis=-2) / jnp.maximum(jnp.sum(m, axis=-2), 1)
        return jnp.concatenate([glob, local], axis=-1)


def time_embedding(t: jax.Array, features: int) -> jax.Array:
    """Sinusoidal features of diffusion time t in [0, 1]: [...] -> [..., features]."""
    half = features // 2
    freqs = jnp.exp(jnp.linspace(0.0, jnp.log(1000.0), half))
    ang = t[..., None] * freqs
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


class Denoiser(nn.Module):
    """v-prediction for a noisy normalised set x_t [..., G, 3] at time t [...], condition [..., C]."""

    width: int
    blocks: int
    time_features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x_t: jax.Array, t: jax.Array, cond: jax.Array) -> jax.Array:
        dt = jnp.dtype(self.dtype)
        dense = lambda n, name, **kw: nn.Dense(n, dtype=dt, name=name, **kw)  # noqa: E731
        norm = lambda name, **kw: nn.LayerNorm(dtype=dt, name=name, **kw)  # noqa: E731
        temb = time_embedding(t, self.time_features)
        c = nn.Dense(self.width, name="cond_in")(jnp.concatenate([cond, temb], axis=-1))
        c = nn.Dense(self.width, name="cond_hidden")(nn.gelu(c))
        h = dense(self.width, "points_in")(x_t)
        for i in range(self.blocks):
            pooled = jnp.max(h, axis=-2)
            film = nn.Dense(2 * self.width, name=f"film_{i}")(nn.gelu(jnp.concatenate([c, pooled], axis=-1)))
            scale, shift = jnp.split(film[..., None, :].astype(dt), 2, axis=-1)
            y = norm(f"norm_{i}", use_scale=False, use_bias=False)(h) * (1 + scale) + shift
            y = dense(self.width, f"mlp_{i}_a")(nn.gelu(y))
            h = h + dense(self.width, f"mlp_{i}_b")(nn.gelu(y))
        out = norm("norm_out")(h)
        out = dense(3, "points_out", kernel_init=nn.initializers.zeros)(nn.gelu(out))
        return out.astype(jnp.float32)


class CompletionModel(nn.Module):
    """Encoder + denoiser, trained together on the completion objective."""

    config: NetworkConfig

    def setup(self):
        self.encoder = PointEncoder(self.config.encoder_widths)
        cfg = self.config
        self.denoiser = Denoiser(cfg.denoiser_width, cfg.denoiser_blocks, cfg.time_features, cfg.denoiser_dtype)

    def encode(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        return self.encoder(x, mask)

    def denoise(self, x_t: jax.Array, t: jax.Array, features: jax.Array) -> jax.Array:
        return self.denoiser(x_t, t, features)

    def __call__(self, x: jax.Array, mask: jax.Array, x_t: jax.Array, t: jax.Array) -> jax.Array:
        return self.denoise(x_t, t, self.encode(x, mask))
