"""Data-parallel PPO over virtual CPU devices gives the single-device result (same total batch)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import jax, jax.numpy as jnp, numpy as np
from toy_env import D, K, ToyEnv
from tactful_jax.agents.ppo import PPOConfig, make_ppo
from tactful_jax.agents.sharding import data_mesh
from tactful_jax.networks import PolicyConfig

cfg = PPOConfig(policy=PolicyConfig(width=16, layers=1, heads=2, head_hidden=(16,)), num_envs=8, unroll_length=4,
                num_minibatches=2, epochs=2, total_updates=3)
out = {"devices": len(jax.devices())}
for n in (None, 1, len(jax.devices())):
    ppo = make_ppo(ToyEnv(), cfg, K, D, mesh=None if n is None else data_mesh(jax.devices()[:n]))
    state = ppo.init(jax.random.PRNGKey(0))
    for _ in range(3):
        state, m = ppo.update(state)
    leaf = state.env_state.obs["state"]
    out[str(n)] = {"params": [np.asarray(x).ravel()[:64].tolist() for x in jax.tree.leaves(state.params)],
                   "metrics": {k: float(v) for k, v in m.items()},
                   "obs_shards": len(leaf.sharding.device_set)}
print(json.dumps(out))
"""


def test_sharded_ppo_matches_one_device():
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"),
           "JAX_PLATFORMS": "cpu"}  # fmt: skip
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(HERE.parent / "agents")], env=env, capture_output=True,
                         text=True, timeout=900)  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4
    assert out["4"]["obs_shards"] == 4 and out["1"]["obs_shards"] == 1  # the scenes really are split
    ref = out["None"]
    for n in ("1", "4"):
        # atol: a tenth of one Adam step at lr 1e-3. Attention's key biases have a gradient of exactly 0 in exact
        # arithmetic (softmax ignores a shift common to all keys): Adam moves them by rounding, ~1e-5 in 24 steps.
        for a, b in zip(ref["params"], out[n]["params"], strict=True):
            np.testing.assert_allclose(b, a, rtol=2e-4, atol=1e-4)
        for k, v in ref["metrics"].items():
            np.testing.assert_allclose(out[n]["metrics"][k], v, rtol=2e-3, atol=1e-5, err_msg=k)
    assert ref["metrics"]["applied"] > 0  # the updates did change the parameters


EVAL_SCRIPT = r"""
import json
import jax, jax.numpy as jnp, numpy as np
from tactful_jax.agents.rollout import run_episodes
from tactful_jax.agents.sharding import data_mesh
from tactful_jax.cli.config import load_config
from tactful_jax.envs import BinSearchEnv
from tactful_jax.envs.bin_search import OBS_SIZE

env = BinSearchEnv(load_config("smoke"))
policy = lambda s, obs, key: (jnp.zeros(12).at[2].set(-1.0).at[6:].set(0.5), s)
out, seen, last = {}, [], {}
k = env.config.history
def on_step(t, state, pstate, action, done):
    last["state"] = state  # after the last step: the episodes' end (all 4 run 4 steps)
    newest = np.asarray(state.obs["state"][:, (k - 1) * OBS_SIZE : k * OBS_SIZE])
    seen.append({"t": t, "done": np.asarray(done).tolist(), "action": np.asarray(action).tolist(), "obs": newest})
for name, mesh in (("one", None), ("four", data_mesh())):
    res, demos = run_episodes(env, policy, jnp.zeros(()), 4, 4, jax.random.PRNGKey(3), record=True, mesh=mesh,
                              on_step=on_step if mesh is None else None)
    out[name] = {"steps": res.steps.tolist(), "init": res.init_distance_m.tolist(),
                 "obs": float(np.abs(demos.obs).sum()), "target": res.target.tolist(),
                 "moved": res.target_moved_m.tolist()}
    if mesh is None:  # on_step saw each step's state after it: the next step's recorded observation
        obs = demos.obs.reshape(4, 4, -1)  # [scene, step, D]: every scene active all 4 steps
        out["hook"] = {"t": [x["t"] for x in seen], "done": [x["done"] for x in seen],
                       "action": seen[0]["action"][0],
                       "obs_err": max(float(np.abs(seen[t]["obs"] - obs[:, t + 1]).max()) for t in range(3))}
        # how far each target moved: its frame in the last state on_step saw against the same scenes' reset
        begin = jax.vmap(env.reset)(jax.random.split(jax.random.split(jax.random.PRNGKey(3))[0], 4))
        adr = np.asarray(env.scene.object_qpos_adr)[res.target.astype(int)]
        frame = lambda st: np.stack([np.asarray(st.pipeline_state.sim.data.qpos)[b, a : a + 3]
                                     for b, a in enumerate(adr)])
        out["moved"] = np.linalg.norm(frame(last["state"]) - frame(begin), axis=-1).tolist()
print(json.dumps(out))
"""


def test_sharded_evaluation_matches_one_device():
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"),
           "JAX_PLATFORMS": "cpu"}  # fmt: skip
    res = subprocess.run([sys.executable, "-c", EVAL_SCRIPT], env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["one"]["target"] == out["four"]["target"] and out["one"]["steps"] == out["four"]["steps"]
    np.testing.assert_allclose(out["four"]["init"], out["one"]["init"], rtol=1e-5)
    np.testing.assert_allclose(out["four"]["obs"], out["one"]["obs"], rtol=1e-4)
    # run_episodes(on_step=...): called after each step with the batch's state after it and the actions
    hook = out["hook"]
    assert hook["t"] == [0, 1, 2, 3] and all(len(d) == 4 for d in hook["done"])
    assert all(not a or b for t in range(3) for a, b in zip(hook["done"][t], hook["done"][t + 1], strict=True))
    assert hook["action"] == [0.0, 0.0, -1.0, 0.0, 0.0, 0.0] + [0.5] * 6
    assert hook["obs_err"] == 0.0
    # target_moved_m: the target's frame at the episode's end against its reset pose, from the states
    # themselves (the objects settle: nothing here holds them still), on one device and four
    assert all(m > 0 for m in out["moved"])
    np.testing.assert_allclose(out["one"]["moved"], out["moved"], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(out["four"]["moved"], out["moved"], rtol=1e-4, atol=1e-7)
