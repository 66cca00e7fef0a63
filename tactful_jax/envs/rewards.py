"""The TACTFUL dynamic reward schedule.

r_t = alpha(t) r_contact + beta(t) r_explore - lambda(t) r_recon with
  r_contact = new points / N_max, r_explore = new voxels / V_max, r_recon = Chamfer / Chamfer_max,
  alpha(t) = a_min + (a_max - a_min) t / T, beta(t) = b_max - (b_max - b_min) t / T,
  lambda(t) = l_min + (l_max - l_min) t / T,
minus `failure_penalty` on the step an episode ends in failure (a safety stop or a misidentification:
not in the paper, whose value is 0; see `RewardWeights.failure_penalty`).

`RewardWeights` is a pytree of arrays: ablations and sweeps `vmap` over it without recompiling.
Switching a term off is a 0/1 weight (`use_contact` etc.), not a Python branch.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RewardWeights:
    """Dynamic reward parameters (all traced leaves). Defaults are the paper's."""

    alpha_min: jax.Array | float = 0.1
    alpha_max: jax.Array | float = 0.5
    beta_min: jax.Array | float = 0.1
    beta_max: jax.Array | float = 0.7
    lambda_min: jax.Array | float = 0.2
    lambda_max: jax.Array | float = 0.6
    n_max: jax.Array | float = 1062.0
    """Contact normaliser N_max: most new points one step can give (one per taxel)."""
    v_max: jax.Array | float = 1.0
    """Explore normaliser V_max. The paper's text says 'voxels in the grid'; with one end-effector
    centre per step at most one voxel is new, so 1 here: a step entering a new voxel earns beta(t)
    (0.7 at t = 0), a step with 30 new points alpha(t) 30 / N_max (0.023 at t = 0 with N_max 128)."""
    chamfer_max_m: jax.Array | float = 0.1
    """Chamfer normaliser (m); Chamfer above it saturates r_recon at 1 (no reconstruction yet)."""
    failure_penalty: jax.Array | float = 0.0
    """Subtracted on the step an episode ends in failure (a safety stop or a misidentification). The
    paper names none (0). Without one a stop is free: from a state whose return-to-go is negative
    (the recon term costs up to lambda(t) every step until the target is reconstructed), ending the
    episode by leaving the workspace is worth more than going on. Sitting still without a
    reconstruction returns -lambda(t) gamma / (1 - gamma) at most: 19.8 at t = 0, 59.4 at T for
    gamma 0.99, the bound on the penalty that makes every stop worse than idling."""
    use_contact: jax.Array | float = 1.0
    use_explore: jax.Array | float = 1.0
    use_recon: jax.Array | float = 1.0


@dataclasses.dataclass(frozen=True)
class RewardTuning:
    """The reward's knobs in an experiment config (`ExperimentConfig.reward`): the schedule, the
    normalisers and the failure penalty. The terms kept come from `ExperimentConfig.reward_pair`.
    Defaults are `RewardWeights`', but N_max, which is the task's points a step unless set."""

    alpha_min: float = RewardWeights.alpha_min
    alpha_max: float = RewardWeights.alpha_max
    beta_min: float = RewardWeights.beta_min
    beta_max: float = RewardWeights.beta_max
    lambda_min: float = RewardWeights.lambda_min
    lambda_max: float = RewardWeights.lambda_max
    n_max: float | None = None
    """Contact normaliser N_max (None: the task's `taxels.max_points`, the most new points a step can add)."""
    v_max: float = RewardWeights.v_max
    chamfer_max_m: float = RewardWeights.chamfer_max_m
    failure_penalty: float = RewardWeights.failure_penalty

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "n_max" and v is None:
                continue
            positive = f.name in ("n_max", "v_max", "chamfer_max_m")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 if positive else v >= 0):
                bound = "> 0" if positive else ">= 0"
                raise ValueError(f"bad reward config: {f.name} must be a number {bound}, got {v!r}")

    def weights(self, task_n_max: float, terms=("contact", "explore", "recon")) -> RewardWeights:
        """`RewardWeights` with only `terms` switched on; N_max `task_n_max` unless this config sets it."""
        on = {f"use_{t}": float(t in terms) for t in ("contact", "explore", "recon")}
        fields = dataclasses.asdict(self) | {"n_max": task_n_max if self.n_max is None else self.n_max}
        return RewardWeights(**{k: float(v) for k, v in fields.items()}, **on)


@struct.dataclass
class RewardTerms:
    """Every term of one step's reward, for logging."""

    total: jax.Array
    contact: jax.Array  # r_contact (unweighted)
    explore: jax.Array  # r_explore (unweighted)
    recon: jax.Array  # r_recon (unweighted, >= 0; subtracted)
    failure: jax.Array  # the failure penalty subtracted this step (0 unless the episode failed here)
    alpha: jax.Array
    beta: jax.Array
    lam: jax.Array


def reward_schedule(weights: RewardWeights, t: jax.Array, horizon: int | jax.Array):
    """(alpha, beta, lambda) at step t of horizon T (paper eq. for the linear schedule)."""
    frac = jnp.asarray(t, jnp.float32) / jnp.asarray(horizon, jnp.float32)
    alpha = weights.alpha_min + (weights.alpha_max - weights.alpha_min) * frac
    beta = weights.beta_max - (weights.beta_max - weights.beta_min) * frac
    lam = weights.lambda_min + (weights.lambda_max - weights.lambda_min) * frac
    return alpha, beta, lam


def tactile_reward(
    weights: RewardWeights,
    t: jax.Array,
    horizon: int | jax.Array,
    new_points: jax.Array,
    new_voxels: jax.Array,
    chamfer_m: jax.Array,
    failed: jax.Array | bool = False,
) -> RewardTerms:
    """One step's reward.

    Args:
      weights: reward parameters (pytree).
      t: step index in the episode, 0..T.
      horizon: T.
      new_points: novel tactile points this step.
      new_voxels: voxels entered for the first time this step.
      chamfer_m: Chamfer-L2 of the current reconstruction to the target (m); `inf` (no
        reconstruction yet) saturates r_recon at 1.
      failed: the episode ends in failure at this step (`failure_penalty` is subtracted).
    """
    alpha, beta, lam = reward_schedule(weights, t, horizon)
    contact = jnp.asarray(new_points, jnp.float32) / weights.n_max
    explore = jnp.asarray(new_voxels, jnp.float32) / weights.v_max
    recon = jnp.minimum(jnp.asarray(chamfer_m, jnp.float32), weights.chamfer_max_m) / weights.chamfer_max_m
    failure = jnp.where(jnp.asarray(failed), jnp.asarray(weights.failure_penalty, jnp.float32), 0.0)
    total = (
        weights.use_contact * alpha * contact
        + weights.use_explore * beta * explore
        - weights.use_recon * lam * recon
        - failure
    )
    return RewardTerms(total=total, contact=contact, explore=explore, recon=recon, failure=failure, alpha=alpha,
                       beta=beta, lam=lam)  # fmt: skip
