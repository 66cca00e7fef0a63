"""The perception model as the env's `embedder` and `completer` (frozen weights closed over)."""

from __future__ import annotations

from flax import struct

from tactful_jax.perception.diffusion import complete, embed
from tactful_jax.perception.train import PerceptionConfig


@struct.dataclass
class EnvHooks:
    embedder: object = struct.field(pytree_node=False)
    completer: object = struct.field(pytree_node=False)


def env_hooks(config: PerceptionConfig, params, sampler_steps: int | None = None) -> EnvHooks:
    """`embedder(points, mask, lower, upper) -> c_t` and `completer(key, points, mask) -> dense`,
    the latter with the in-loop sampler (`config.loop_sampler_steps`) unless told otherwise."""
    steps = sampler_steps or config.loop_sampler_steps

    def embedder(points, mask, lower, upper):
        return embed(config.network, params, points, mask, lower, upper)

    def completer(key, points, mask):
        return complete(config.network, params, key, points, mask, config.completion_points, steps)

    return EnvHooks(embedder, completer)
