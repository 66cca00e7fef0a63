"""How many contacts are active while the heuristic explores: the evidence for `max_contact_points`.

MJX runs every candidate contact of every geom pair through the narrow phase, then keeps the
`max_contact_points` deepest for the constraint solver, whose size (4 rows per pyramidal contact)
sets much of a step's cost (constraint Jacobians and solver about a third of it on the CPU,
`step_profile.py`). Here the scene is built with no cap, the heuristic drives `--batch` scenes for
`--steps` control steps, and after each step the contacts with distance < 0 (those the solver acts
on) are counted per scene.

Metrics: `contact_candidates` (the uncapped slot count), `active_contacts` (`stat` mean, p50, p95,
p99, max over the scene-steps of running episodes; a finished scene holds) and `steps_over_cap`
(fraction of those scene-steps with more active contacts than `cap`, for each `--caps`: where it
is 0 a cap that size drops no acting contact).

  python benchmarks/contact_count.py --config paper --batch 8 --steps 200     # CPU
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit  # noqa: E402

from tactful_jax.agents import heuristic  # noqa: E402
from tactful_jax.agents.rollout import broadcast_batch, hold_finished  # noqa: E402
from tactful_jax.cli.config import load_config  # noqa: E402
from tactful_jax.envs import BinSearchEnv  # noqa: E402

UNCAPPED = 1_000_000


def active_counts(env: BinSearchEnv, batch: int, steps: int, seed: int) -> tuple[int, np.ndarray]:
    """(candidate contact slots, [steps, batch] active contacts, -1 once a scene's episode has ended)
    of a heuristic rollout; finished scenes hold, as in `rollout.run_episodes`."""
    hcfg = heuristic.make_heuristic(env)

    @jax.jit
    def step(carry, _):
        state, memory, finished = carry
        action, memory = jax.vmap(lambda m, o: heuristic.act(hcfg, m, o))(memory, state.obs["state"])
        nxt = hold_finished(finished, jax.vmap(env.step)(state, action), state)
        active = jnp.sum(nxt.pipeline_state.sim.data._impl.contact.dist < 0, axis=-1)
        return (nxt, memory, finished | (nxt.done > 0)), jnp.where(finished, -1, active)

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), batch))
    memory = broadcast_batch(heuristic.init_state(hcfg), batch)
    slots = int(state.pipeline_state.sim.data._impl.contact.dist.shape[-1])
    carry, counts = (state, memory, jnp.zeros(batch, bool)), []
    for _ in range(steps):  # one compiled step, outputs left on the device until the end
        carry, n = step(carry, None)
        counts.append(n)
    return slots, np.asarray(jnp.stack(counts))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="paper")
    ap.add_argument("--set", default="{}", help="JSON overrides of the task config")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--caps", type=int, nargs="+", default=[32, 40, 48, 64])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    overrides = json.loads(args.set)
    scene = {**overrides.get("scene", {}), "max_contact_points": UNCAPPED}
    env = BinSearchEnv(load_config(args.config, {**overrides, "scene": scene}))
    slots, counts = active_counts(env, args.batch, args.steps, args.seed)
    counts = counts[counts >= 0]  # scene-steps of running episodes
    fields = dict(config=args.config, overrides=overrides, steps=args.steps, seed=args.seed, policy="heuristic",
                  batch=args.batch)  # fmt: skip
    emit("contact_count", "contact_candidates", slots, "contacts", args.out, **fields)
    for stat, v in (("mean", counts.mean()), ("p50", np.percentile(counts, 50)), ("p95", np.percentile(counts, 95)),
                    ("p99", np.percentile(counts, 99)), ("max", counts.max())):  # fmt: skip
        emit("contact_count", "active_contacts", round(float(v), 2), "contacts", args.out, stat=stat, **fields)
    for cap in args.caps:
        emit("contact_count", "steps_over_cap", round(float(np.mean(counts > cap)), 5), "fraction", args.out,
             cap=cap, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
