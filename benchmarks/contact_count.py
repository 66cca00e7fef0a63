"""How many contacts are active while the heuristic explores: the evidence for `max_contact_points`
and `max_geom_pairs`.

MJX runs every candidate contact of every geom pair through the narrow phase, then keeps the
`max_contact_points` deepest for the constraint solver, whose size (4 rows per pyramidal contact)
sets much of a step's cost (constraint Jacobians and solver about a third of it on the CPU,
`step_profile.py`). Here the scene is built with no cap, the heuristic drives `--batch` scenes for
`--steps` control steps, and after each step the contacts with distance < 0 (those the solver acts
on) are counted per scene.

Before its narrow phase MJX keeps, per geom-type group, only the `max_geom_pairs` pairs whose
bounding spheres are nearest; a pair culled there yields no contact even if it penetrates. So at
every counted state the collision is also run with each `--geom-pair-caps` cap (contacts still
uncapped) and its acting contacts are compared with the uncapped collision's at the same state.

Metrics: `contact_candidates` (the uncapped slot count), `active_contacts` (`stat` mean, p50, p95,
p99, max over the scene-steps of running episodes; a finished scene holds), `steps_over_cap`
(fraction of those scene-steps with more active contacts than `cap`, for each `--caps`: where it
is 0 a cap that size drops no acting contact), `penetration_m` (`stat` p50, p99, max of the depth
of the acting contacts: what a cheaper solver costs in accuracy, with `--set` scene overrides),
and per `geom_pair_cap`: `steps_dropping_contacts` (fraction of scene-steps where that cap loses
an acting contact) and `dropped_contacts` (`stat` mean, max acting contacts lost per scene-step).

  python benchmarks/contact_count.py --config paper --batch 8 --steps 200     # CPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit  # noqa: E402
from mujoco.mjx._src import collision_driver  # noqa: E402

from tactful_jax.agents import heuristic  # noqa: E402
from tactful_jax.agents.rollout import broadcast_batch, hold_finished  # noqa: E402
from tactful_jax.cli.config import load_config  # noqa: E402
from tactful_jax.envs import BinSearchEnv  # noqa: E402
from tactful_jax.sim import make_scene  # noqa: E402

UNCAPPED = 1_000_000


def active_counts(env: BinSearchEnv, batch: int, steps: int, seed: int, pair_caps=()) -> tuple[int, dict]:
    """(candidate contact slots, {name: [steps, batch, ...]}) of a heuristic rollout; finished scenes
    hold, as in `rollout.run_episodes`. `active`: acting contacts (-1 once a scene's episode has
    ended); `depth`: each slot's penetration (0 where not acting); `dropped`: [.., len(pair_caps)]
    acting contacts the collision loses at that state with `max_geom_pairs` at each cap."""
    hcfg = heuristic.make_heuristic(env)
    full = env.scene.mjx_model
    capped = [
        make_scene(dataclasses.replace(env.config.scene, max_geom_pairs=c, max_contact_points=UNCAPPED)).mjx_model
        for c in pair_caps
    ]

    def acting(m, d):
        return jnp.sum(collision_driver.collision(m, d)._impl.contact.dist < 0)

    @jax.jit
    def step(carry, _):
        state, memory, finished = carry
        action, memory = jax.vmap(lambda m, o: heuristic.act(hcfg, m, o))(memory, state.obs["state"])
        nxt = hold_finished(finished, jax.vmap(env.step)(state, action), state)
        data = nxt.pipeline_state.sim.data
        dist = data._impl.contact.dist
        active = jnp.sum(dist < 0, axis=-1)
        here = jax.vmap(lambda d: acting(full, d))(data)
        lost = [here - jax.vmap(lambda d, m=m: acting(m, d))(data) for m in capped]
        dropped = jnp.stack(lost, -1) if lost else jnp.zeros((batch, 0), jnp.int32)
        out = dict(active=jnp.where(finished, -1, active),
                   depth=jnp.where(finished[:, None], 0.0, jnp.maximum(-dist, 0)),
                   dropped=jnp.where(finished[:, None], -1, dropped))  # fmt: skip
        return (nxt, memory, finished | (nxt.done > 0)), out

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), batch))
    memory = broadcast_batch(heuristic.init_state(hcfg), batch)
    slots = int(state.pipeline_state.sim.data._impl.contact.dist.shape[-1])
    carry, counts = (state, memory, jnp.zeros(batch, bool)), []
    for _ in range(steps):  # one compiled step, outputs left on the device until the end
        carry, n = step(carry, None)
        counts.append(n)
    return slots, {k: np.asarray(jnp.stack([c[k] for c in counts])) for k in counts[0]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="paper")
    ap.add_argument("--set", default="{}", help="JSON overrides of the task config")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--caps", type=int, nargs="+", default=[32, 40, 48, 64])
    ap.add_argument("--geom-pair-caps", type=int, nargs="*", default=[8, 12, 16, 24])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    overrides = json.loads(args.set)
    if any(c < 1 for c in args.geom_pair_caps):
        raise SystemExit(f"--geom-pair-caps must be >= 1, got {args.geom_pair_caps}")
    scene = {**overrides.get("scene", {}), "max_contact_points": UNCAPPED, "max_geom_pairs": UNCAPPED}
    env = BinSearchEnv(load_config(args.config, {**overrides, "scene": scene}))
    slots, out = active_counts(env, args.batch, args.steps, args.seed, args.geom_pair_caps)
    running = out["active"] >= 0  # scene-steps of running episodes
    counts, depth, dropped = out["active"][running], out["depth"][running], out["dropped"][running]
    fields = dict(config=args.config, overrides=overrides, steps=args.steps, seed=args.seed, policy="heuristic",
                  batch=args.batch)  # fmt: skip
    emit("contact_count", "contact_candidates", slots, "contacts", args.out, **fields)
    for stat, v in (("mean", counts.mean()), ("p50", np.percentile(counts, 50)), ("p95", np.percentile(counts, 95)),
                    ("p99", np.percentile(counts, 99)), ("max", counts.max())):  # fmt: skip
        emit("contact_count", "active_contacts", round(float(v), 2), "contacts", args.out, stat=stat, **fields)
    for cap in args.caps:
        emit("contact_count", "steps_over_cap", round(float(np.mean(counts > cap)), 5), "fraction", args.out,
             cap=cap, **fields)  # fmt: skip
    depth = depth[depth > 0]
    for stat, q in (("p50", 50), ("p99", 99), ("max", 100)):
        v = float(np.percentile(depth, q)) if depth.size else 0.0
        emit("contact_count", "penetration_m", round(v, 6), "m", args.out, stat=stat, contacts=int(depth.size),
             **fields)  # fmt: skip
    for i, cap in enumerate(args.geom_pair_caps):
        lost = dropped[:, i]
        if lost.min() < 0:
            raise SystemExit(f"geom pair cap {cap} found more acting contacts than the uncapped collision")
        emit("contact_count", "steps_dropping_contacts", round(float(np.mean(lost > 0)), 5), "fraction", args.out,
             geom_pair_cap=cap, **fields)  # fmt: skip
        for stat, v in (("mean", lost.mean()), ("max", lost.max())):
            emit("contact_count", "dropped_contacts", round(float(v), 4), "contacts", args.out, stat=stat,
                 geom_pair_cap=cap, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
