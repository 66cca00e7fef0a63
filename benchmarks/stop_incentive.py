"""Is a safety stop worth more than going on? The reward's terms along a policy's episodes and, at
each step, the discounted return-to-go G_t of going on as the policy does against what a stop there
returns (-P: the failure penalty, `RewardTuning.failure_penalty`; the paper's is 0).

Where G_t < -P a stop beats the policy's own continuation, and PPO, which improves on the policy it
starts from, is pushed to stop there: to leave the workspace (the cheapest stop) once the episode's
return-to-go turns negative (the recon term costs up to lambda(t) a step until the target is
reconstructed). One rollout gives every P: the env's own penalty is taken out of its rewards and P
put in on the steps an episode failed (a safety stop or a misidentification).

  python benchmarks/stop_incentive.py --config experiment_paper --envs 4 --steps 800 --out s.jsonl
  python benchmarks/stop_incentive.py --run runs/exp/bc --envs 4 --steps 800     # a BC actor, a PPO run

Rows: the weighted terms' mean a step (`contact_term` alpha r_contact, `explore_term` beta r_explore,
`recon_term` -lambda r_recon), `new_voxel_rate` (steps entering a new voxel), `return_to_go_mean`
and, for each P, `stop_beats_continuing` (the fraction of steps with G_t < -P). A step counts if its
episode ended within the rollout (G_t is exact) or if it lies `--tail` steps or more before the
rollout's end (G_t truncated there: gamma^300 = 0.05 at 0.99).

`--reward-sets` scores the same rollout under other rewards (JSON `RewardTuning` overrides of the
experiment's, e.g. '{"v_max": 171000, "n_max": 1}'): the steps' new points, new voxels, Chamfer
term and failures are the policy's whatever the reward, so a policy that does not read the reward
(the heuristic; any fixed actor) gives every setting from one rollout (`rescored_terms`; the
env's own setting, rebuilt the same way, must reproduce the env's rewards, or the script stops).
Each set's rows carry it as `reward_set`; `chamfer_max_m` cannot change (r_recon is clipped at it).
`--phase-edges 0 320 1200` adds `contact_step_rate` (steps adding a tactile point) and `new_voxel_rate`
over each scene's first-episode steps [0, 320) and [320, 1200) (rows with `phase`): what a PPO update's
`rollout_contact_frac` sees at the same steps while its scenes run in phase.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402


def returns_to_go(rewards: np.ndarray, active: np.ndarray, gamma: float) -> np.ndarray:
    """[B, T] discounted sums of each episode's own rewards from t on (0 where not active)."""
    g = np.zeros(rewards.shape, np.float64)
    acc = np.zeros(rewards.shape[0], np.float64)
    for t in range(rewards.shape[1] - 1, -1, -1):
        acc = np.where(active[:, t], rewards[:, t] + gamma * acc, 0.0)
        g[:, t] = acc
    return g


def stop_incentive(rewards, failed, active, ended, gamma: float, penalties, env_penalty: float, tail: int) -> dict:
    """{P: fraction of the counted steps with G_t < -P} and the counted mask [B, T]. `rewards`, `failed`,
    `active` [B, T] (a step taken; it failed the episode), `ended` [B] (the episode ended in the rollout);
    `env_penalty`: the failure penalty already in `rewards`."""
    rewards, failed, active = (np.asarray(x) for x in (rewards, failed, active))
    if not (rewards.shape == failed.shape == active.shape and rewards.ndim == 2):
        raise ValueError(f"rewards, failed and active must be [B, T] alike, got {rewards.shape}, {failed.shape}, "
                         f"{active.shape}")  # fmt: skip
    base = rewards + env_penalty * failed
    steps = rewards.shape[1]
    counted = active & (np.asarray(ended)[:, None] | (np.arange(steps) < steps - tail)[None])
    out = {}
    for p in penalties:
        g = returns_to_go(base - p * failed, active, gamma)
        out[p] = float((g[counted] < -p).mean()) if counted.any() else float("nan")
    return out, counted


def phase_rates(values: np.ndarray, active: np.ndarray, edges) -> list:
    """[((lo, hi), fraction of the active steps t in [lo, hi) with values > 0, their number)] for
    consecutive `edges`; `values`, `active` [B, T]. NaN where a phase holds no active step."""
    t = np.arange(values.shape[1])[None]
    out = []
    for lo, hi in zip(edges, edges[1:], strict=False):
        phase = active & (t >= lo) & (t < hi)
        out.append(((lo, hi), float((values[phase] > 0).mean()) if phase.any() else float("nan"), int(phase.sum())))
    return out


def rescored_terms(r: dict, recorded, weights, horizon: int):
    """The env's `RewardTerms` of recorded steps under `weights` (`RewardWeights`), through its own
    `tactile_reward`, before any failure penalty ([B, T] float32 arrays). `r` holds the env's [B, T]
    metrics r_contact, r_explore, r_recon, steps and unstable, recorded under `recorded` (the env's
    `RewardWeights`): r_contact x N_max is a step's new points, r_explore x V_max its new voxels and
    r_recon x Chamfer_max its Chamfer, clipped there. An unstable step's total is 0, as in the env."""
    import jax

    from tactful_jax.envs.rewards import tactile_reward

    if float(weights.chamfer_max_m) != float(recorded.chamfer_max_m):
        raise ValueError(f"chamfer_max_m cannot change ({float(recorded.chamfer_max_m)} recorded): r_recon is "
                         "clipped at it")  # fmt: skip
    points, voxels = r["r_contact"] * float(recorded.n_max), r["r_explore"] * float(recorded.v_max)
    terms = tactile_reward(weights, r["steps"], horizon, points, voxels, r["r_recon"] * float(recorded.chamfer_max_m))
    terms = jax.tree.map(np.asarray, terms)
    return terms.replace(total=np.where(r["unstable"] > 0, 0.0, terms.total))


def reward_set_weights(exp, env_weights, override: dict):
    """The env's `RewardWeights` with the `RewardTuning` fields of `override` changed (its terms
    kept); N_max None is the task's points a step. Unknown fields or bad values are refused."""
    from tactful_jax.agents.experiment import RewardTuning

    known = {f.name for f in dataclasses.fields(RewardTuning)}
    if not isinstance(override, dict) or set(override) - known:
        bad = sorted(set(override) - known) if isinstance(override, dict) else override
        raise ValueError(f"--reward-sets: {bad!r} is not a set of RewardTuning fields ({sorted(known)})")
    tuning = dataclasses.replace(exp.reward, **override)  # validates the values
    n_max = env_weights.n_max if tuning.n_max is None else tuning.n_max
    fields = {f: getattr(tuning, f) for f in known - {"n_max"}}
    return env_weights.replace(n_max=float(n_max), **{k: float(v) for k, v in fields.items()})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", default="heuristic", help="'heuristic' (with --config/--set), a BC folder or a PPO run")
    ap.add_argument("--config", default="experiment_smoke")
    ap.add_argument("--set", default="", help="JSON overrides of the experiment config")
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=0, help="steps a scene (0: the config's eval_steps)")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--gamma", type=float, default=0.0, help="discount (0: the experiment's ppo.discount)")
    ap.add_argument("--penalties", type=float, nargs="+", default=[0.0, 5.0, 10.0, 20.0, 60.0])
    ap.add_argument("--tail", type=int, default=300, help="steps before the rollout's end not counted")
    ap.add_argument(
        "--reward-sets",
        nargs="*",
        default=[],
        metavar="JSON",
        help="RewardTuning overrides to score the same rollout under (a policy that ignores the reward)",
    )
    ap.add_argument(
        "--phase-edges",
        type=int,
        nargs="*",
        default=[],
        metavar="STEP",
        help="also the rates by episode phase: steps [e0, e1), [e1, e2), ... of each scene's rollout",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    edges = args.phase_edges
    if edges and (len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False)) or edges[0] < 0):
        raise SystemExit(f"--phase-edges must be two or more increasing steps >= 0, got {edges}")
    if args.envs < 1 or args.steps < 0 or args.tail < 0 or min(args.penalties) < 0 or not 0 <= args.gamma < 1:
        raise SystemExit("--envs >= 1, --steps >= 0, --tail >= 0, --penalties >= 0 and 0 <= --gamma < 1")
    import jax

    from tactful_jax.agents.rollout import run_episodes
    from tactful_jax.cli.learn import load_policy

    ns = argparse.Namespace(config=args.config, set=args.set, objects=None, cache_dir="")
    exp, env, policy, pstate, method = load_policy(args.run, ns)
    try:
        sets = [json.loads(s) for s in args.reward_sets]
        set_weights = [reward_set_weights(exp, env.weights, o) for o in sets]
    except (ValueError, TypeError) as e:
        raise SystemExit(f"--reward-sets: {e}") from None
    steps = args.steps or exp.eval_steps
    if args.tail >= steps:
        raise SystemExit(f"--tail {args.tail} leaves no step of {steps} counted")
    if edges and edges[-1] > steps:
        raise SystemExit(f"--phase-edges {edges} go past the rollout's {steps} steps")
    gamma = args.gamma or exp.ppo.discount
    names = ("reward", "r_contact", "r_explore", "r_recon", "steps", "unstable", "failure_safety",
             "failure_misidentified")  # fmt: skip
    rec = {n: [] for n in (*names, "active")}
    was_done = np.zeros(args.envs, bool)

    def on_step(t, state, _ps, _action, done):
        nonlocal was_done
        m = jax.device_get({n: state.metrics[n] for n in names})
        for n in names:
            rec[n].append(np.asarray(m[n], np.float64))
        rec["active"].append(~was_done)
        was_done = np.asarray(done).copy()

    run_episodes(env, policy, pstate, args.envs, steps, jax.random.PRNGKey(args.seed), on_step=on_step)
    r = {n: np.stack(v, axis=1) for n, v in rec.items()}  # [B, T]
    active = r["active"].astype(bool)
    # a failure is penalised unless its step was unstable (which pays 0, as in the env)
    failed = ((r["failure_safety"] > 0) | (r["failure_misidentified"] > 0)) & ~(r["unstable"] > 0)
    horizon = env.config.horizon
    own = rescored_terms(r, env.weights, env.weights, horizon).total - float(env.weights.failure_penalty) * failed
    worst = float(np.abs(np.where(active, own - r["reward"], 0.0)).max())
    if worst > 1e-4 * max(1.0, float(env.weights.failure_penalty)):
        raise SystemExit(f"the env's rewards rebuilt from its terms differ by {worst:.3g}: reweighting is not exact")
    fields = dict(batch=args.envs, steps=steps, seed=args.seed, method=method, run=args.run, config=args.config,
                  set=args.set or None, gamma=gamma, tail=args.tail, episodes_ended=int(was_done.sum()),
                  safety_stops=int((r["failure_safety"] * active).sum()))  # fmt: skip
    emit("stop_incentive", "new_voxel_rate", float((r["r_explore"][active] > 0).mean()), "fraction", args.out, **fields)
    emit("stop_incentive", "contact_step_rate", float((r["r_contact"][active] > 0).mean()), "fraction", args.out,
         **fields)  # fmt: skip
    for name, key in (("contact_step_rate", "r_contact"), ("new_voxel_rate", "r_explore")):
        for (lo, hi), rate, n in phase_rates(r[key], active, edges):
            emit("stop_incentive", name, rate, "fraction", args.out, **fields, phase=[lo, hi], phase_steps=n)
    for override, w in [(None, env.weights), *zip(sets, set_weights, strict=True)]:
        emit_set(rescored_terms(r, env.weights, w, horizon), w, failed, active, was_done, gamma, args,
                 fields | dict(reward_set=override, env_failure_penalty=float(w.failure_penalty)))  # fmt: skip


def emit_set(terms, w, failed, active, ended, gamma, args, fields) -> None:
    """The rows of one reward setting `w` from its `rescored_terms` (whose total has no failure penalty)."""
    fractions, counted = stop_incentive(terms.total, failed & active, active, ended, gamma, args.penalties, 0.0,
                                        args.tail)  # fmt: skip
    weighted = {"contact_term": terms.alpha * terms.contact * float(w.use_contact),
                "explore_term": terms.beta * terms.explore * float(w.use_explore),
                "recon_term": -terms.lam * terms.recon * float(w.use_recon)}  # fmt: skip
    g0 = returns_to_go(terms.total - float(w.failure_penalty) * failed, active, gamma)
    fields = fields | dict(counted_steps=int(counted.sum()))
    for name, v in weighted.items():
        emit("stop_incentive", name, float(v[active].mean()), "reward/step", args.out, **fields)
    emit("stop_incentive", "return_to_go_mean", float(g0[counted].mean()), "reward", args.out, **fields)
    for p, frac in fractions.items():
        emit("stop_incentive", "stop_beats_continuing", frac, "fraction", args.out, **(fields | {"failure_penalty": p}))


if __name__ == "__main__":
    main()
