"""Task environments: rewards, termination, the bin-search task."""

from tactful_jax.envs.rewards import RewardTerms, RewardWeights, reward_schedule, tactile_reward

__all__ = ["RewardTerms", "RewardWeights", "reward_schedule", "tactile_reward"]
