"""The perception model as the env's `embedder` and `completer` (frozen weights closed over)."""

from __future__ import annotations

import dataclasses

from flax import struct

from tactful_jax.perception.diffusion import complete, embed
from tactful_jax.perception.train import PerceptionConfig


@struct.dataclass
class EnvHooks:
    embedder: object = struct.field(pytree_node=False)
    completer: object = struct.field(pytree_node=False)


def env_hooks(config: PerceptionConfig, params, sampler_steps: int | None = None, sampler=None) -> EnvHooks:
    """`embedder(points, mask, lower, upper) -> c_t` and `completer(key, points, mask) -> dense`.

    The completer is the distilled sampler when `sampler` = (SamplerConfig, student params) is
    given (its `student_steps`, in its `denoiser_dtype`), else DDIM on the teacher with
    `sampler_steps` (default `config.loop_sampler_steps`). The embedder is always the teacher's
    encoder (the student shares it)."""

    def embedder(points, mask, lower, upper):
        return embed(config.network, params, points, mask, lower, upper)

    if sampler is not None:
        from tactful_jax.perception.sampler import merge

        scfg, student = sampler
        network = dataclasses.replace(config.network, denoiser_dtype=scfg.denoiser_dtype)
        merged, steps = merge(params, student), sampler_steps or scfg.student_steps
    else:
        network, merged, steps = config.network, params, sampler_steps or config.loop_sampler_steps

    def completer(key, points, mask):
        return complete(network, merged, key, points, mask, config.completion_points, steps)

    return EnvHooks(embedder, completer)
