"""DAgger for the BC stage: the expert labels the states the learner reaches (Ross et al., 2011).

Behaviour cloning fits the expert's actions on the expert's own states; the cloned actor then drifts
to states the expert never visits (on the paper task its BC'd actor touched objects 20-50x less often
than the heuristic at the same steps, README), where it was never taught. A DAgger round rolls out a
mixture: each scene is driven for its whole episode by the expert with probability beta, else by the
learner (the BC actor's deterministic action), while the expert runs beside it in every scene,
updating its memory from the same observations, and its action is what the round records. The
rounds' samples join the demonstrations and BC is fitted again on all of them.

The heuristic reads only the policy observation and its own memory, so it labels any state the
learner reaches. `tactful pretrain-bc` runs the rounds when `bc.dagger_rounds` > 0.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tactful_jax.agents.rollout import Demos, broadcast_batch


class MixtureState(NamedTuple):
    expert: object  # the expert's memory [B, ...]
    drive: jax.Array  # [B] bool: the expert's action is taken (else the learner's)
    label: jax.Array  # [B, A] the expert's action of the last step (what the round records)


def mixture(learner, expert):
    """The round's policy (for `run_episodes(batched_state=True, label=label)`): each step the expert
    acts on the observation (its memory advances in every scene) and the learner too; the scene takes
    the expert's action where `drive`, else the learner's. Both are `(state, obs, key) -> (action, state)`;
    the learner's state is not kept (a BC actor has none)."""

    def policy(s: MixtureState, obs, key):
        k_expert, k_learner = jax.random.split(key)
        a_expert, memory = expert(s.expert, obs, k_expert)
        a_learner, _ = learner(jnp.zeros(()), obs, k_learner)
        return jnp.where(s.drive, a_expert, a_learner), MixtureState(memory, s.drive, a_expert)

    return policy


def label(s: MixtureState) -> jax.Array:
    return s.label


def init_mixture(expert_state, num_envs: int, action_size: int, beta: float, key: jax.Array) -> MixtureState:
    """The batch's starting state: the expert's memory in every scene, the expert driving each scene with
    probability `beta` (one draw per scene from `key`)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"DAgger's beta (the expert drives a scene with it) must lie in [0, 1], got {beta}")
    drive = jax.random.uniform(key, (num_envs,)) < beta
    return MixtureState(broadcast_batch(expert_state, num_envs), drive, jnp.zeros((num_envs, action_size)))


def round_beta(beta: float, r: int) -> float:
    """The expert's share of round r (1, 2, ...): beta ** r, Ross et al.'s decaying mixture."""
    if r < 1:
        raise ValueError(f"DAgger rounds count from 1, got {r}")
    return float(beta) ** r


def concat(parts: list[Demos]) -> Demos:
    """One dataset of several (the demonstrations, then each round's samples): their episode ids
    renumbered so that no two parts share one (`Demos.rows` builds a window from its own episode's steps)."""
    if not parts:
        raise ValueError("no demonstrations to join")
    history = {p.history for p in parts}
    if len(history) != 1:
        raise ValueError(f"demonstrations recorded with different histories k: {sorted(history)}")
    shapes = {(p.obs.shape[1], p.extra.shape[1], p.action.shape[1]) for p in parts}
    if len(shapes) != 1:
        raise ValueError(f"demonstrations of different sizes (obs, extra, action): {sorted(shapes)}")
    offset, episodes = 0, []
    for p in parts:
        ep = np.asarray(p.episode)
        episodes.append(ep + offset)
        offset += int(ep.max()) + 1 if len(ep) else 0
    cat = lambda name: np.concatenate([np.asarray(getattr(p, name)) for p in parts])  # noqa: E731
    return Demos(cat("obs"), cat("extra"), cat("action"), np.concatenate(episodes), cat("t"), history.pop())
