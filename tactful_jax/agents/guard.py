"""The contact reflexes (`deploy.student.guard_action`): a distilled student's (`StudentConfig.guard`)
and, as part of the env, every policy's in an experiment (`ExperimentConfig.guard`, `GuardedEnv`).

A safety shield: the action a policy chose passes through them before the env steps. They read only
the newest observation's end-effector position and taxels (what the policy sees), and they are the
heuristic's own reflexes (`heuristic.make_heuristic`), so the heuristic's actions pass through
nearly unchanged. For PPO they are part of the env's dynamics: the policy's log-probability stays
that of the action it sampled, the env steps with the guarded one. `guard_changed` (a metric of each
step, `rollout_guard_changed` in training) says how often they changed an action.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State, Wrapper

from tactful_jax.deploy import student as np_student

HARDWARE_OBS = np_student.PROPRIO_SIZE + np_student.NUM_TAXELS
"""The first 1083 values of o_t (p, j, h, f) are what the hardware gives."""


@dataclasses.dataclass(frozen=True)
class GuardConfig:
    """The contact reflexes applied to a student's action (`deploy.student.guard_action`), or to every
    policy's in an experiment (`GuardedEnv`), from the newest frame; the defaults are the heuristic
    teacher's own (`heuristic.make_heuristic`).
    A student of the first GPU runs drove its fingers into a bin wall at 0.3 of the largest step
    down while its teacher's label already said retreat (benchmarks/results/safety_stops.jsonl,
    `--student`): a link went from 0 to 25 N in one step and past the 40 N limit in the next."""

    enabled: bool = False
    low_speed: float = 0.25
    """Translation limit below the walls' top (fraction of the largest step; upwards free)."""
    touch_speed: float = 0.2
    """Translation limit while any taxel reads above `contact_threshold` (fraction of full scale)."""
    contact_threshold: float = 0.02
    backoff_threshold: float = 0.3
    """A taxel above this fraction of full scale, below the walls' top: retreat straight up."""
    link_backoff: float = 1.5
    """One link's taxels summing above this (fractions of full scale), below the walls' top: retreat."""
    wall_clearance_m: float = 0.05
    """Below the walls' top, no x, y step takes the end-effector centre closer than this to the bin's
    inner walls (the teacher's targets keep its open hand's half width, `open_wall_clearance_m`;
    0: the walls themselves). The same students hit the walls with the fingertips in one step from
    0 N at 0.25 of the largest step down: the speed limits and the retreat come too late for that.
    The one teacher move it changes: from below the walls' top towards a target outside the bin
    (travel over the walls), the teacher rises and moves out together; the guard rises first."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "enabled" and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise ValueError(f"bad guard config: {f.name} must be a number, got {v!r}")
        for k in ("low_speed", "touch_speed"):
            if not 0 < getattr(self, k) <= 1:
                raise ValueError(f"bad guard config: {k} must be in (0, 1], got {getattr(self, k)}")
        for k in ("contact_threshold", "backoff_threshold", "link_backoff"):
            if not getattr(self, k) > 0:
                raise ValueError(f"bad guard config: {k} must be > 0, got {getattr(self, k)}")
        if not self.wall_clearance_m >= 0:
            raise ValueError(f"bad guard config: wall_clearance_m must be >= 0, got {self.wall_clearance_m}")


def guard_from_json(text: str) -> GuardConfig:
    """An enabled `GuardConfig` with the JSON object `text`'s fields over the defaults (the CLIs'
    `--guard-set '{"link_backoff": 1.0}'`); an unknown field, a bad value or `"enabled": false` is refused."""
    from tactful_jax.config_utils import build_config

    try:
        overrides = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"bad guard overrides {text!r}: not JSON ({e})") from None
    if not isinstance(overrides, dict):
        raise ValueError(f"bad guard overrides {text!r}: a JSON object of GuardConfig fields, e.g. "
                         '\'{"link_backoff": 1.0}\'')  # fmt: skip
    if overrides.get("enabled", True) is not True:
        raise ValueError(f"bad guard overrides {text!r}: they configure the guard, which stays enabled")
    return build_config(GuardConfig, {**overrides, "enabled": True}, "guard.")


def guard_constants(env, config: GuardConfig) -> dict:
    """The guard's JSON constants for `env`: `config`'s limits, the EE height of the walls' top
    (where the open hand's fingertips reach it), the bin's inner walls in x, y, the workspace box
    (the frame's p maps it to [-1, 1]), the largest step and the links of the taxels (the
    heuristic's: `make_heuristic`)."""
    from tactful_jax.agents.heuristic import make_heuristic

    h = make_heuristic(env)
    g = {k: float(v) for k, v in dataclasses.asdict(config).items() if k != "enabled"}
    g |= {"wall_top_m": float(h.wall_height_m + h.tip_offset_m), "bin_lower_m": list(h.bin_lower_m),
          "bin_upper_m": list(h.bin_upper_m), "workspace_lower": list(h.workspace_lower),
          "workspace_upper": list(h.workspace_upper), "max_translation_m": float(h.max_translation_m),
          "taxel_link": [int(i) for i in np.asarray(h.kinematics.taxel_link)],
          "links": len(h.kinematics.parent)}  # fmt: skip
    np_student.check_guard(g)
    return g


class GuardedEnv(Wrapper):
    """`env` (a `BinSearchEnv`, unbatched) whose every action passes through the contact reflexes
    of `config` first; `guard_changed` (1.0: they changed the action) joins its metrics."""

    def __init__(self, env, config: GuardConfig):
        if not config.enabled:
            raise ValueError("GuardedEnv: the guard config is not enabled (GuardConfig(enabled=True))")
        super().__init__(env)
        self.guard_config = config
        self.guard = np_student.guard_arrays(guard_constants(env, config))

    def guarded_action(self, state: State, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(the action the env steps with, whether the guard changed `action`) for `state`'s newest
        observation (its p and f)."""
        frame = state.pipeline_state.history[-1, :HARDWARE_OBS]
        guarded = np_student.guard_action(self.guard, action, frame, xp=jnp)
        return guarded, jnp.any(guarded != action)

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        return state.replace(metrics={**state.metrics, "guard_changed": jnp.zeros((), jnp.float32)})

    def step(self, state: State, action: jax.Array) -> State:
        guarded, changed = self.guarded_action(state, action)
        nxt = self.env.step(state, guarded)
        return nxt.replace(metrics={**nxt.metrics, "guard_changed": changed.astype(jnp.float32)})


__all__ = ["HARDWARE_OBS", "GuardConfig", "GuardedEnv", "guard_constants", "guard_from_json"]
