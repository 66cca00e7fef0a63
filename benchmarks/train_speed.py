"""Training throughput: our jitted PPO update vs Brax's own PPO trainer, same env and network.

Both drive the same `BinSearchEnv` (the experiment's task and perception) with the same
transformer actor and privileged critic (`tactful_jax.networks`), the same number of scenes,
unroll length, minibatches and epochs. Ours: env steps per second of `ppo.update` after the
first (compiling) update. Brax: `brax.training.agents.ppo.train` with a network factory that
wraps our networks; its throughput from wall time between progress callbacks after the first.

Metrics: train_env_steps_per_s, brax_train_env_steps_per_s.

  python benchmarks/train_speed.py --config experiment_smoke --updates 3          # CPU
  python benchmarks/train_speed.py --config experiment_paper --set '{"ppo": {"num_envs": 1024}}'  # GPU
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
from _common import emit, peak_memory_gb  # noqa: E402


def _brax_factory(nets):
    """A Brax `network_factory` returning PPONetworks around our actor and critic."""
    from brax.training import networks as bnet
    from brax.training.agents.ppo import networks as ppo_networks

    def factory(observation_size, action_size, preprocess_observations_fn=lambda x, y: x, **_):
        def policy_apply(processor_params, params, obs):
            obs = preprocess_observations_fn(obs, processor_params)
            return nets.actor.apply(params, obs["state"])

        def value_apply(processor_params, params, obs):
            obs = preprocess_observations_fn(obs, processor_params)
            return nets.critic.apply(params, obs["privileged_state"])[..., 0]

        policy = bnet.FeedForwardNetwork(init=lambda key: nets.init(key)["actor"], apply=policy_apply)
        value = bnet.FeedForwardNetwork(init=lambda key: nets.init(key)["critic"], apply=value_apply)
        return ppo_networks.PPONetworks(policy_network=policy, value_network=value,
                                        parametric_action_distribution=nets.dist)  # fmt: skip

    return factory


def _shim_device_put_replicated() -> None:
    """Brax 0.14.2's PPO trainer calls `jax.device_put_replicated`, which JAX 0.10 removed (it now
    raises AttributeError): supply the drop-in JAX's migration guide gives (stack one copy per
    device; the jit-based pmap takes it as its mapped input)."""
    import jax.numpy as jnp

    def device_put_replicated(x, devices):
        return jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)

    jax.device_put_replicated = device_put_replicated


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="experiment_smoke")
    ap.add_argument("--set", default="")
    ap.add_argument("--updates", type=int, default=3, help="timed updates (after a compiling one)")
    ap.add_argument("--skip-brax", action="store_true")
    ap.add_argument("--skip-ours", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.agents.ppo import make_ppo
    from tactful_jax.cli.config import load_config
    from tactful_jax.cli.learn import _env, _networks
    from tactful_jax.envs.bin_search import OBS_SIZE

    exp = load_config(args.config, json.loads(args.set) if args.set else {}, cls=ExperimentConfig)
    p = exp.ppo
    env = _env(exp)
    nets = _networks(env, exp)
    steps_per_update = p.num_envs * p.unroll_length
    fields = dict(config=args.config, batch=p.num_envs, unroll_length=p.unroll_length, epochs=p.epochs,
                  num_minibatches=p.num_minibatches, policy=dict(width=p.policy.width, layers=p.policy.layers),
                  perception=exp.perception, shape_completion=exp.shape_completion, lr_schedule=p.lr_schedule,
                  update_normalizer=p.update_normalizer, obs_clip=p.policy.obs_clip)  # fmt: skip

    if not args.skip_ours:
        ppo = make_ppo(env, p, env.config.history, OBS_SIZE)
        state = ppo.init(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        state, m = ppo.update(state)
        jax.block_until_ready(m)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.updates):
            state, m = ppo.update(state)
        jax.block_until_ready(m)
        ours = steps_per_update * args.updates / (time.perf_counter() - t0)
        emit("train_speed", "train_env_steps_per_s", round(ours, 1), "steps/s", args.out, method="ours",
             first_update_s=round(compile_s, 2), devices=1, **fields)  # fmt: skip
        if jax.devices()[0].platform != "cpu":
            emit("train_speed", "gpu_memory_gb", round(peak_memory_gb() or float("nan"), 3), "GiB", args.out,
                 method="ours", **fields)  # fmt: skip
    if args.skip_brax:
        return

    from brax.training.agents.ppo import train as brax_ppo

    _shim_device_put_replicated()
    times = []
    # Brax: one training step collects batch_size * num_minibatches unrolls of unroll_length (one per scene).
    if p.num_envs % p.num_minibatches:
        raise SystemExit("Brax needs num_envs divisible by num_minibatches for the same update layout")
    train = functools.partial(
        brax_ppo.train, environment=env, num_timesteps=steps_per_update * (args.updates + 1), num_envs=p.num_envs,
        episode_length=p.episode_length or env.config.horizon, unroll_length=p.unroll_length,
        batch_size=p.num_envs // p.num_minibatches,
        num_minibatches=p.num_minibatches, num_updates_per_batch=p.epochs, learning_rate=p.learning_rate,
        entropy_cost=p.entropy_cost, discounting=p.discount, gae_lambda=p.gae_lambda, clipping_epsilon=p.clip,
        normalize_observations=p.normalize_observations, network_factory=_brax_factory(nets),
        num_evals=args.updates + 1, run_evals=False, seed=0,
        progress_fn=lambda step, metrics: times.append((int(step), time.perf_counter())),
    )  # fmt: skip
    t0 = time.perf_counter()
    train()
    if len(times) >= 3:
        (s0, t_a), (s1, t_b) = times[1], times[-1]
        rate = (s1 - s0) / (t_b - t_a)
    else:
        rate = float("nan")
    emit("train_speed", "brax_train_env_steps_per_s", round(rate, 1), "steps/s", args.out, method="brax_ppo",
         callbacks=len(times), total_s=round(time.perf_counter() - t0, 2), **fields)  # fmt: skip


if __name__ == "__main__":
    main()
