"""Task environments: rewards, termination, the bin-search task."""

from tactful_jax.envs.bin_search import (
    ACTION_SIZE,
    OBS_SIZE,
    OBS_SIZES,
    BinSearchEnv,
    TaskConfig,
    TaskState,
    randomize_model,
)
from tactful_jax.envs.rewards import RewardTerms, RewardTuning, RewardWeights, reward_schedule, tactile_reward

__all__ = [
    "ACTION_SIZE",
    "OBS_SIZE",
    "OBS_SIZES",
    "BinSearchEnv",
    "RewardTerms",
    "RewardTuning",
    "RewardWeights",
    "TaskConfig",
    "TaskState",
    "randomize_model",
    "reward_schedule",
    "tactile_reward",
]
