"""How far one PPO optimiser step moves the paper's actor: the approximate KL (the quantity PPO's early
stop and the adaptive rate read, `losses.approx_kl`) between the policy that sampled a minibatch and the
policy after Adam steps on the clipped surrogate, against the learning rate.

Synthetic data (not the task's): standard-normal observations in the task's layout and standard-normal
advantages, the paper's networks (configs' ppo.policy) and PPO's optimiser (gradient clip 0.5, Adam). The
actor is fresh (`init`) or behaviour-cloned for `--bc-epochs` on clipped-normal expert actions (`bc`:
many exactly at the +-1 bounds, like the heuristic's). Each of `--steps` steps takes the next minibatch
of `--batch` samples; the KL after n steps is measured on a held-out minibatch of the same policy's
samples, so it is what the next minibatch step of a PPO update would see. `--demos DIR/demos.npz`
(collect-demos): the task's observations and the heuristic's actions instead (advantages synthetic).

Metrics: ppo_step_kl (after 1 step and after --steps), actor_entropy (the actor's, nats, Brax's
NormalTanh estimate), actor_loc_abs_mean / _max (|the Gaussian's mean| before tanh over the samples),
actor_std_mean / _min (its standard deviation), with `method` init | bc, `lr`, `steps`, `batch` the
minibatch, `obs_std_min` and `obs_clip` (the config's ppo.policy); BC's rows name `bc_target_max`
(`BCConfig.target_max`: the expert actions fit clipped to it).
`--set` overrides the config as `tactful train --set` does, e.g. '{"bc": {"target_max": 0.97}}'.

  python benchmarks/ppo_step_kl.py --out benchmarks/results/ppo_step_kl.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from functools import partial

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit, synthetic_demos  # noqa: E402


def kl_by_step(nets, clip, steps, params, data, lr):
    """[steps] KL on the held-out minibatch (data's last) after each Adam step (PPO's optimiser at rate `lr`)
    on minibatch i's clipped surrogate. data: (policy obs, raw actions, their log-probs, advantages), each
    [steps + 1, B, ...]."""
    import jax
    import optax

    from tactful_jax.agents import losses
    from tactful_jax.agents.ppo import PPOConfig, make_optimizer

    obs, raw, old, adv = data
    log_prob = lambda p, i: nets.dist.log_prob(nets.actor_logits(p, obs[i]), raw[i])  # noqa: E731
    surrogate = lambda p, i: losses.ppo_policy_loss(log_prob(p, i), old[i], adv[i], clip)  # noqa: E731
    opt = make_optimizer(PPOConfig(learning_rate=1.0, total_updates=1_000_000))  # rate ~1, scaled by lr below

    def step(c, i):
        p, s = c
        u, s = opt.update(jax.grad(surrogate)(p, i), s, p)
        p = optax.apply_updates(p, jax.tree.map(lambda x: lr * x, u))
        return (p, s), losses.approx_kl(log_prob(p, steps), old[steps])

    return jax.lax.scan(step, (params, opt.init(params)), jax.numpy.arange(steps))[1]


def main() -> None:
    import jax
    import jax.numpy as jnp

    from tactful_jax.agents.bc import train_bc
    from tactful_jax.agents.ppo import add_to_normalizer, init_normalizer, normalize_observations
    from tactful_jax.agents.rollout import Demos
    from tactful_jax.envs.bin_search import OBS_SIZE
    from tactful_jax.networks import make_policy_networks

    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="experiment_paper", help="whose networks (ppo.policy)")
    ap.add_argument("--lrs", type=float, nargs="+", default=[1e-3, 3e-4, 1e-4, 3e-5])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--bc-samples", type=int, default=4000)
    ap.add_argument("--bc-epochs", type=int, default=3)
    ap.add_argument("--set", default="", help="JSON overrides of the config, as `tactful train --set`")
    ap.add_argument("--methods", nargs="+", default=["init", "bc"], choices=["init", "bc"])
    ap.add_argument("--demos", default="", help="a demos.npz (collect-demos) instead of synthetic data")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    # with --demos the task's own observations and the heuristic's actions (advantages stay synthetic)
    exp, nets, demos = synthetic_demos(args.config, 0 if args.demos else args.bc_samples, saturate=1.0,
                                       overrides=args.set)  # fmt: skip
    source = {"synthetic": True}
    if args.demos:
        demos = Demos.load(args.demos)
        sizes = (demos.action.shape[1], demos.extra.shape[1])
        nets = make_policy_networks(exp.ppo.policy, demos.history, OBS_SIZE, *sizes)
        source = {"synthetic": False, "demos": args.demos, "demo_samples": len(demos.t)}
    source.update(obs_std_min=exp.ppo.policy.obs_std_min, obs_clip=exp.ppo.policy.obs_clip, set=args.set)
    n_policy = nets.policy_obs_size
    # the pool the minibatches come from: (steps + 1 held out) x batch windows
    pool = jnp.asarray(demos.windows()[: (args.steps + 1) * args.batch])
    if len(pool) < (args.steps + 1) * args.batch:
        raise ValueError(f"{len(demos.t)} samples < (steps + 1) x batch = {(args.steps + 1) * args.batch}")
    for method in args.methods:
        if method == "bc":
            cfg = dataclasses.replace(exp.bc, policy=exp.ppo.policy, epochs=args.bc_epochs)  # as pretrain-bc
            bc = train_bc(nets, demos, jnp.asarray(demos.action), cfg)
            params, normalizer = bc.params, bc.normalizer
            fields = {"bc_val_loss": float(bc.val_loss[-1]), "bc_epochs": args.bc_epochs,
                      "bc_target_max": cfg.target_max}  # fmt: skip
        else:
            params = nets.init(jax.random.PRNGKey(0))
            normalizer = add_to_normalizer(init_normalizer(pool.shape[-1]), pool, exp.ppo.policy)
            fields = {}
        obs = normalize_observations(pool, normalizer, exp.ppo.policy.obs_clip)[..., :n_policy]
        logits = nets.actor_logits(params, obs)
        raw = nets.dist.sample_no_postprocessing(logits, jax.random.PRNGKey(1))
        old = nets.dist.log_prob(logits, raw)
        adv = jax.random.normal(jax.random.PRNGKey(2), old.shape)
        entropy = float(jnp.mean(nets.dist.entropy(logits, jax.random.PRNGKey(3))))
        emit("ppo_step_kl", "actor_entropy", entropy, "nats", args.out, method=method, batch=len(pool),
             config=args.config, **source, **fields)  # fmt: skip
        gauss = nets.dist.create_dist(logits)  # the Gaussian before tanh (Brax's loc, scale)
        loc, std = jnp.abs(gauss.loc), gauss.scale
        for name, v in (("actor_loc_abs_mean", jnp.mean(loc)), ("actor_loc_abs_max", jnp.max(loc)),
                        ("actor_std_mean", jnp.mean(std)), ("actor_std_min", jnp.min(std))):  # fmt: skip
            emit("ppo_step_kl", name, float(v), "pre-tanh", args.out, method=method, batch=len(pool),
                 config=args.config, **source, **fields)  # fmt: skip
        split = lambda x: x.reshape(args.steps + 1, args.batch, *x.shape[1:])  # noqa: E731
        run = jax.jit(partial(kl_by_step, nets, exp.ppo.clip, args.steps))
        data = tuple(split(x) for x in (obs, raw, old, adv))
        for lr in args.lrs:
            kls = [float(x) for x in run(params, data, jnp.float32(lr))]
            for n in sorted({1, args.steps}):
                emit("ppo_step_kl", "ppo_step_kl", kls[n - 1], "nats", args.out, method=method, lr=lr, steps=n,
                     batch=args.batch, config=args.config, kl_by_step=kls, **source, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
