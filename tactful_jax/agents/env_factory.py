"""Build the task env with its perception: the frozen encoder for c_t, the completer for rewards."""

from __future__ import annotations

from tactful_jax.envs import BinSearchEnv, TaskConfig
from tactful_jax.envs.rewards import RewardWeights
from tactful_jax.perception.hooks import env_hooks
from tactful_jax.perception.pretrained import DEFAULT_WEIGHTS, load_sampler, load_weights, weights_path


def make_env(
    config: TaskConfig = TaskConfig(),
    perception: str | None = DEFAULT_WEIGHTS,
    reward_weights: RewardWeights | None = None,
    perception_path: str | None = None,
) -> BinSearchEnv:
    """The TACTFUL env with the shipped perception weights `perception` (or a weights folder at
    `perception_path`); `perception=None` keeps the fixed placeholder embedding and raw clouds
    (then `config.shape_completion` must be False). The completer is the folder's distilled
    sampler when it ships one, else few-step DDIM."""
    if perception is None and perception_path is None:
        return BinSearchEnv(config, reward_weights)
    path = perception_path or weights_path(perception)
    pconfig, params = load_weights(path)
    hooks = env_hooks(pconfig, params, sampler=load_sampler(path, params))
    return BinSearchEnv(config, reward_weights, embedder=hooks.embedder, completer=hooks.completer)
