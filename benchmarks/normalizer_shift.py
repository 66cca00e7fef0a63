"""How far the observation normaliser's update moves a BC'd actor on observations its demonstrations
did not cover: what PPO's first update does to the BC prior before any gradient step (PPO logs the
same quantity per update as `normalizer_kl`).

From a demos.npz (collect-demos), each episode in turn is held out: BC (the config's networks,
`--bc-epochs`) on the others, then the held-out episode's samples are normalised by BC's normaliser
(what the BC actor acts on) and by BC's normaliser updated with them (what PPO's next rollout uses).
Metrics: normalizer_kl (the approximate KL between the two policies on actions the first samples,
`losses.approx_kl`), obs_abs_max (the largest normalised policy observation under BC's normaliser),
log_ratio_abs_max, held_out_bc_loss (L_BC of the BC actor on the held-out episode: how well it imitates
the heuristic in a scene it did not see; the fit's own validation samples come from the scenes it saw),
each with `held_out` (the episode), `obs_clip` (`PolicyConfig.obs_clip`; BC is
fit under the same clip), `obs_std_min` (`PolicyConfig.obs_std_min`, the normaliser's smallest standard
deviation, BC's and the update's) and `batch` (the held-out samples). Every clip is run with every floor.

  python benchmarks/normalizer_shift.py --demos DIR/demos.npz --clips none 10 5 --std-mins 1e-6 0.1 \
      --out benchmarks/results/normalizer_shift.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402


def main() -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tactful_jax.agents import losses
    from tactful_jax.agents.bc import train_bc
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.agents.ppo import add_to_normalizer, normalize_observations
    from tactful_jax.agents.rollout import Demos
    from tactful_jax.cli.config import load_config
    from tactful_jax.envs.bin_search import OBS_SIZE
    from tactful_jax.networks import make_policy_networks

    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", required=True, help="a demos.npz (collect-demos)")
    ap.add_argument("--config", default="experiment_paper", help="whose networks (ppo.policy)")
    ap.add_argument("--clips", nargs="+", default=["none", "10"], help="obs_clip values ('none': not clipped)")
    ap.add_argument("--std-mins", nargs="+", type=float, default=None,
                    help="obs_std_min values (default: the config's)")  # fmt: skip
    ap.add_argument("--bc-epochs", type=int, default=30)
    ap.add_argument("--set", default="", help="JSON overrides of the config, as `tactful train --set`")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    clips = [None if c == "none" else float(c) for c in args.clips]
    exp = load_config(args.config, json.loads(args.set) if args.set else None, ExperimentConfig)
    demos = Demos.load(args.demos)
    episodes = np.unique(demos.episode)
    if len(episodes) < 2:
        raise ValueError(f"{args.demos} holds {len(episodes)} episode(s): holding one out needs at least 2")
    windows = demos.windows()
    floors = args.std_mins or [exp.ppo.policy.obs_std_min]
    for clip, floor in itertools.product(clips, floors):
        policy = dataclasses.replace(exp.ppo.policy, obs_clip=clip, obs_std_min=floor)
        nets = make_policy_networks(policy, demos.history, OBS_SIZE, demos.action.shape[1], demos.extra.shape[1])
        for held in episodes:
            keep = np.where(demos.episode != held)[0]
            sub = Demos(demos.obs[keep], demos.extra[keep], demos.action[keep], demos.episode[keep], demos.t[keep],
                        history=demos.history)  # fmt: skip
            bc_cfg = dataclasses.replace(exp.bc, policy=policy, epochs=args.bc_epochs)  # as pretrain-bc
            bc = train_bc(nets, sub, jnp.asarray(sub.action), bc_cfg)
            pool = jnp.asarray(windows[demos.episode == held])
            updated = add_to_normalizer(bc.normalizer, pool, policy)
            n = nets.policy_obs_size
            seen = normalize_observations(pool, bc.normalizer, clip)[..., :n]
            logits = nets.actor_logits(bc.params, seen)
            moved = nets.actor_logits(bc.params, normalize_observations(pool, updated, clip)[..., :n])
            raw = nets.dist.sample_no_postprocessing(logits, jax.random.PRNGKey(1))
            old, new = nets.dist.log_prob(logits, raw), nets.dist.log_prob(moved, raw)
            fields = dict(held_out=int(held), obs_clip=clip, obs_std_min=floor, batch=len(pool),
                          bc_epochs=args.bc_epochs, bc_val_loss=float(bc.val_loss[-1]), demos=args.demos,
                          demo_samples=len(demos.t), config=args.config, set=args.set,
                          bc_target_max=bc_cfg.target_max)  # fmt: skip
            emit("normalizer_shift", "normalizer_kl", float(losses.approx_kl(new, old)), "nats", args.out, **fields)
            emit("normalizer_shift", "obs_abs_max", float(jnp.max(jnp.abs(seen))), "std", args.out, **fields)
            emit("normalizer_shift", "log_ratio_abs_max", float(jnp.max(jnp.abs(new - old))), "nats", args.out,
                 **fields)  # fmt: skip
            # L_BC on the held-out episode (the BC actor's mean actions against the heuristic's; the fit's
            # own validation loss is on samples of the episodes it saw)
            expert = jnp.clip(jnp.asarray(demos.action[demos.episode == held]), -bc_cfg.target_max, bc_cfg.target_max)
            held_loss = losses.bc_loss(nets.mode(bc.params, seen), expert)
            emit("normalizer_shift", "held_out_bc_loss", float(held_loss), "action^2", args.out, **fields)


if __name__ == "__main__":
    main()
