"""One experiment: task, perception, demonstrations, BC, PPO and evaluation settings, typed.

`configs/experiment_*.json` override these fields (nested: `ppo`, `ppo.policy`, `bc`); the CLI
saves the resolved config beside every output.
"""

from __future__ import annotations

import dataclasses

from tactful_jax.agents.bc import BCConfig
from tactful_jax.agents.guard import GuardConfig
from tactful_jax.agents.heuristic import HeuristicTuning
from tactful_jax.agents.ppo import PPOConfig
from tactful_jax.envs.rewards import RewardTuning
from tactful_jax.networks import PolicyConfig


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    task: str = "paper"
    """Named task config (configs/<task>.json) or a path."""
    perception: str | None = "default"
    """Shipped perception weights for c_t and completion (None: the placeholder embedding)."""
    shape_completion: bool = True
    """Score the reconstruction reward on the completed cloud (Table III's 'with completion')."""
    reward_pair: tuple[str, ...] = ("contact", "explore", "recon")
    """Reward terms kept (Table II ablates pairs); the others get weight 0."""
    reward: RewardTuning = RewardTuning()
    """The reward's schedule, normalisers and failure penalty (defaults: the paper's, no penalty)."""
    guard: GuardConfig = GuardConfig()
    """The contact reflexes every policy of the experiment acts through (`agents.guard.GuardedEnv`:
    demonstrations, BC's and PPO's rollouts, every evaluation), a safety shield; off by default (the
    paper's policy acts unshielded). The heuristic's own reflexes, so its actions pass nearly unchanged."""
    ppo: PPOConfig = PPOConfig()
    bc: BCConfig = BCConfig()
    heuristic: HeuristicTuning = HeuristicTuning()
    """The heuristic's knobs: the baseline's evaluation, the demonstrations it records, a
    distillation it teaches."""
    demo_envs: int = 256
    demo_steps: int = 2000
    eval_envs: int = 256
    eval_steps: int = 2000
    checkpoint_every: int = 10
    """PPO updates between checkpoints."""
    seed: int = 0

    def __post_init__(self):
        known = {"contact", "explore", "recon"}
        if not self.reward_pair or set(self.reward_pair) - known:
            raise ValueError(f"reward_pair must be a non-empty subset of {sorted(known)}, got {self.reward_pair}")
        if min(self.demo_envs, self.demo_steps, self.eval_envs, self.eval_steps, self.checkpoint_every) < 1:
            raise ValueError("demo/eval sizes and checkpoint_every must be >= 1")


SMOKE_POLICY = PolicyConfig(width=32, layers=1, heads=2, head_hidden=(32,))
