"""A trivial env in the task's observation layout: the best action is written in the observation."""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

K, D, A = 2, 3, 2


@struct.dataclass
class ToyState:
    goal: jax.Array
    history: jax.Array
    mask: jax.Array
    step: jax.Array


class ToyEnv(Env):
    """Reward -||a - goal||^2 with goal (in (-0.8, 0.8)^2) shown in the newest observation; 8 steps."""

    horizon = 8

    def _obs(self, ts):
        flat = jnp.concatenate([ts.history.reshape(-1), ts.mask.astype(jnp.float32)])
        return {"state": flat, "privileged_state": jnp.concatenate([flat, ts.goal[:1]])}

    def reset(self, rng):
        goal = jax.random.uniform(rng, (A,), minval=-0.8, maxval=0.8)
        o = jnp.concatenate([goal, jnp.ones(1)])
        ts = ToyState(goal, jnp.zeros((K, D)).at[-1].set(o), jnp.array([False, True]), jnp.zeros((), jnp.int32))
        zero = jnp.zeros(())
        return State(ts, self._obs(ts), zero, zero, {"success": zero})

    def step(self, state, action):
        ts = state.pipeline_state
        reward = -jnp.sum((action - ts.goal) ** 2)
        o = jnp.concatenate([ts.goal, jnp.ones(1)])
        ts = ts.replace(history=jnp.concatenate([ts.history[1:], o[None]]), mask=jnp.ones(K, bool), step=ts.step + 1)
        done = (ts.step >= self.horizon).astype(jnp.float32)
        return state.replace(pipeline_state=ts, obs=self._obs(ts), reward=reward, done=done,
                             metrics={"success": (reward > -0.01).astype(jnp.float32)})  # fmt: skip

    @property
    def observation_size(self):
        return {"state": (K * D + K,), "privileged_state": (K * D + K + 1,)}

    @property
    def action_size(self):
        return A

    @property
    def backend(self):
        return "toy"
