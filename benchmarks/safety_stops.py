"""What led to each safety stop of the heuristic's (or a distilled student's) evaluation: the steps
before it, as the hand felt them.

Runs `tactful eval`'s episodes (the same scenes, seed and step function: `run_episodes(on_step=...)`
reads the state after each step without changing what is stepped; it steps one at a time where the
evaluation steps 50 in one compiled scan, the same to float rounding, which a long episode's contacts
may amplify) and, for every episode a safety stop
ends, writes one row: the rules it broke, the step, and for the `--window` steps before it the largest
hand link's simulator force, what its taxels read (sum and peak, fractions of full scale: what the
heuristic's link backoff sees), the heuristic's phase, timer and hand action, the end-effector height,
and the contacts loading that link at the stop (the other geom's name and the normal force). Each
of those contacts also says where it is on the link (`taxel_cover`): how far its point is from the
nearest of the link's taxels that faces it (a taxel's normal within 60 degrees of the link's outward
contact normal) and from the nearest taxel at all, how deep it is, and the cosine between that
outward normal and the commanded translation (`travel_cos`: near 1, the arm drove the link into
it; None while the hand is not translated). A force the taxels can feel
has a facing taxel within a few mm (their pitch is 3-5 mm); a contact on a side without taxels (a
finger's back or flank) has none. At the end, `stop_causes` rows count the stops by the heuristic's
motion at the stop (`motion`), the side of the link that took the force and what it met, and a
`stop_summary` row counts the spikes, the driven and descending ones (`stop_summary`); `--summarise
FILE` writes that row for the stops of a committed rows file instead (one per run: commit, set, seed,
batch, steps), for runs made before it existed.

  python benchmarks/safety_stops.py --config experiment_paper --envs 12 --steps 2000 --seed 7 --out s.jsonl

With `--student RUN` (a `tactful distill` folder) the episodes are the student's evaluation
(`distill.evaluate`'s scenes for `--envs` and `--seed`, `--randomised` for the sensor randomisation;
one step at a time, likewise),
the action is the student's and each row also has the teacher's label for the same steps (the
heuristic runs beside the student on its states; phase and timer are the teacher's):

  python benchmarks/safety_stops.py --student runs/distill --envs 12 --steps 1200 --seed 7 --out s.jsonl

`--guard`: the same student with the contact reflexes (`distill.GuardConfig`) it was not trained with
(or the default ones instead of its own); `--guard-set '{"link_backoff": 1.0}'`: with those fields changed.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402

FACING_COS = 0.5
"""A taxel faces a contact when its outward normal is within 60 degrees of the link's outward contact
normal (`taxel_cover`)."""
TAXELLED_MM = 6.0
"""A stop's contact is on the taxelled side of its link when a facing taxel lies within this of its
point (`stop_causes`): about 1.5 taxel pitches, since MuJoCo puts the point midway into the overlap."""
WHERE_KEYS = ("contact_pos", "contact_normal", "contact_dist", "taxel_pos", "taxel_normal")
"""The probe's per-contact and per-taxel geometry, fetched only on a step where a safety stop ends an
episode."""


def taxel_cover(contact_pos, outward, taxel_pos, taxel_normal, cos_min: float = FACING_COS):
    """For contacts at `contact_pos` [C, 3] with the link's outward normals `outward` [C, 3] (unit)
    and the link's taxels at `taxel_pos` [T, 3] with outward normals `taxel_normal` [T, 3]:
    ([C] distance (m) to the nearest taxel that faces each contact, inf where none does; [C] distance
    to the nearest taxel)."""
    import numpy as np

    d = np.linalg.norm(np.asarray(taxel_pos)[None] - np.asarray(contact_pos)[:, None], axis=-1)  # [C, T]
    facing = np.asarray(outward) @ np.asarray(taxel_normal).T > cos_min
    return np.where(facing, d, np.inf).min(axis=1, initial=np.inf), d.min(axis=1, initial=np.inf)


def motion(phase: int, timer: int, explore_steps: int, probes: int) -> str:
    """The heuristic's motion on the step that left it in `phase` with `timer` (its state after the
    step; `heuristic.act`): "sweep", or within an exploration's probe (its fraction done, as `act`
    reads it) "approach" (< 0.4: to the ring pose 5 cm above the probe's height, hand opening),
    "descend" (< 0.45: down to that height, hand opening), "grasp" (< 0.8: closing, the descent
    going on where the hand has not reached the height) or "release" (opening), with "_turn" on odd
    probes (a partial grasp and a wrist turn)."""
    from tactful_jax.agents import heuristic

    if phase == heuristic.SWEEP:
        return "sweep"
    per = max(explore_steps // probes, 1)
    t = max(timer - 1, 0)  # the timer the step acted on
    frac = (t % per) / per
    name = "approach" if frac < 0.4 else "descend" if frac < 0.45 else "grasp" if frac < 0.8 else "release"
    return name + ("_turn" if (t // per) % probes % 2 == 1 else "")


def met(geom: str, objects: list, target: int) -> str:
    """What a contact's other geom is: "target", "distractor" (another object's piece or hull), "wall"
    or "floor" (the bin's)."""
    if geom.startswith("obj"):
        return "target" if int(geom[3 : geom.index("_")]) == target else "distractor"
    if geom.startswith("bin_wall") or geom.startswith("bin_plane"):
        return "wall"
    if geom == "bin_floor":
        return "floor"
    raise ValueError(f"a hand contact with an unexpected geom {geom!r} (objects {objects})")


def stop_summary(rows: list) -> dict:
    """What a run's force stops (`link_force_n` rows whose rules include "force") were, counted:
    `force_stops`; `spikes` (from under 1 N on the step before: a force no reflex sees coming);
    `driven` (the largest contact's `travel_cos` > 0.5: the arm drove the link into it); `descending`
    (the commanded translation's z below -0.05 of the largest step); `untaxelled` (no facing taxel
    within TAXELLED_MM); the largest contact's median depth (mm), over all stops and over the spikes, and
    the peaks' median, p90 and max (N)."""
    import numpy as np

    stops = [r for r in rows if "force" in r["rules"]]
    top = [r["contacts"][0] for r in stops if r["contacts"]]
    peaks = [r["force_n"][-1] for r in stops]
    spikes = [r for r in stops if len(r["force_n"]) < 2 or r["force_n"][-2] < 1.0]
    spike_depth = [r["contacts"][0]["depth_mm"] for r in spikes if r["contacts"]]
    return {
        "force_stops": len(stops),
        "spikes": len(spikes),
        "driven": sum(c["travel_cos"] is not None and c["travel_cos"] > 0.5 for c in top),
        "descending": sum(r["translate"][2] < -0.05 for r in stops),
        "untaxelled": sum(r["side"] == "untaxelled" for r in stops),
        "median_depth_mm": float(np.median([c["depth_mm"] for c in top])) if top else None,
        "spike_median_depth_mm": float(np.median(spike_depth)) if spike_depth else None,
        "median_peak_n": float(np.median(peaks)) if peaks else None,
        "p90_peak_n": float(np.percentile(peaks, 90)) if peaks else None,
        "max_peak_n": float(max(peaks)) if peaks else None,
    }


def probe_fn(env):
    """state -> per scene: link forces [L], per-link taxel sum and peak [L], EE [3], each contact's
    normal force [N], geoms [N, 2] and hand links [N, 2] (MJX's JAX contacts; not MuJoCo Warp), and
    how far the hand is pushed off its commanded pose (`heuristic.weld_deflection`, m); and
    (WHERE_KEYS) each contact's point [N, 3], normal [N, 3] (from geom 0 to geom 1) and distance [N]
    (negative: overlap), each taxel's world position and outward normal [T, 3]."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from tactful_jax import sim
    from tactful_jax.agents import heuristic
    from tactful_jax.envs.bin_search import OBS_SIZE, TAXEL_OFFSET
    from tactful_jax.sim import hand as hand_lib
    from tactful_jax.sim import taxels as tx

    model = env.taxel_model
    link_of_taxel = jnp.asarray(model.link_index)
    n_links = len(model.hand_body_ids)
    geom_link = jnp.asarray(model.geom_hand_link)
    k = env.config.history
    box = lambda x: tuple(float(v) for v in x)  # noqa: E731
    hcfg = heuristic.HeuristicConfig(workspace_lower=box(env.workspace_lower), workspace_upper=box(env.workspace_upper),
                                     history=k)  # fmt: skip

    def one(state):
        data = state.pipeline_state.sim.data
        if data.impl == mjx.Impl.WARP:
            raise ValueError("safety_stops reads MJX's JAX contacts: run it with the JAX implementation")
        newest = state.obs["state"][(k - 1) * OBS_SIZE : k * OBS_SIZE]
        f = newest[TAXEL_OFFSET : TAXEL_OFFSET + hand_lib.NUM_TAXELS]
        geoms = data._impl.contact.geom
        taxel_pos, taxel_normal = tx.taxel_frames(model, data)
        return {
            "link_force": tx.link_normal_forces(model, data),
            "taxel_sum": jax.ops.segment_sum(f, link_of_taxel, num_segments=n_links),
            "taxel_max": jax.ops.segment_max(f, link_of_taxel, num_segments=n_links),
            "ee": sim.ee_center(env.scene, state.pipeline_state.sim),
            "contact_force": tx.contact_normal_forces(data),
            "contact_geom": geoms,
            "contact_link": geom_link[geoms],
            "deflection": heuristic.weld_deflection(hcfg, state.obs["state"]),
            "contact_pos": data._impl.contact.pos,
            "contact_normal": data._impl.contact.frame[:, 0],
            "contact_dist": data._impl.contact.dist,
            "taxel_pos": taxel_pos,
            "taxel_normal": taxel_normal,
        }

    return jax.jit(jax.vmap(one))


ENDINGS = ("success", "failure_misidentified", "failure_safety", "timeout", "unstable")
"""The env's outcome metrics (`BinSearchEnv.step`), in the order `how_ended` reads them."""


def how_ended(metrics: dict, i: int) -> str:
    """How episode i ended, from its last step's metrics ({name: [B]}): the first of ENDINGS that
    is set (a step that succeeded and stopped at once counts as a success), else "none"."""
    return next((k for k in ENDINGS if metrics[k][i] > 0), "none")


def make_tracer(env, window: int, emit_row, samples: list | None = None, endings: dict | None = None):
    """on_step(t, state, heuristic_state, action [B, 12], done [B], label [B, 12] | None): keeps the
    last `window` steps of each running episode and calls `emit_row(row)` when a safety stop ends one.
    `samples`, when given, gets (the hand's deflection m, its largest link force N) of every running
    scene at every step; `endings`, when given, gets {episode: (its last step, how it ended: one of
    ENDINGS, the env's outcome metrics)} of every episode that ends."""
    import jax
    import numpy as np

    from tactful_jax.envs.bin_search import SAFETY_RULES
    from tactful_jax.sim import hand as hand_lib

    probe = probe_fn(env)
    geom_names = [env.scene.mj_model.geom(i).name or f"geom{i}" for i in range(env.scene.mj_model.ngeom)]
    objects = list(env.config.scene.objects)
    link_of_taxel = np.asarray(env.taxel_model.link_index)
    history, reported = {}, {}

    def on_step(t, state, hstate, action, done, label=None):
        out = probe(state)
        p = jax.device_get({k: v for k, v in out.items() if k not in WHERE_KEYS})
        phase, timer = jax.device_get((hstate.phase, hstate.timer))
        act, done = np.asarray(action), np.asarray(done)
        lab = None if label is None else np.asarray(label)
        m = jax.device_get({k: state.metrics[k] for k in (*ENDINGS, *(f"safety_{r}" for r in SAFETY_RULES))})
        new = np.array([not reported.get(i) for i in range(len(done))])  # a finished episode holds its metrics
        if np.any(new & (done > 0) & (m["failure_safety"] > 0)):
            p |= jax.device_get({k: out[k] for k in WHERE_KEYS})
        for i in range(len(done)):
            if reported.get(i):
                continue
            h = history.setdefault(i, collections.deque(maxlen=window))
            if samples is not None:
                samples.append((float(p["deflection"][i]), float(np.max(p["link_force"][i]))))
            h.append({"step": t + 1, "link_force": p["link_force"][i], "deflection": float(p["deflection"][i]),
                      "taxel_sum": p["taxel_sum"][i], "taxel_max": p["taxel_max"][i], "ee_z": float(p["ee"][i, 2]),
                      "phase": int(phase[i]),
                      "timer": int(timer[i]), "hand": act[i, 6:].round(2).tolist(),
                      "rotate": act[i, 3:6].round(2).tolist(),
                      "translate": act[i, :3].round(2).tolist(),
                      "label": None if lab is None else lab[i, :12].round(2).tolist()})  # fmt: skip
            if not done[i]:
                continue
            reported[i] = True
            if endings is not None:
                endings[i] = (t + 1, how_ended(m, i))
            if m["failure_safety"][i] <= 0:
                continue
            link = int(np.argmax(p["link_force"][i]))
            on_link = (p["contact_link"][i] == link).any(axis=1) & (p["contact_force"][i] > 0)
            first = p["contact_link"][i][on_link][:, 0] == link  # the link is the contact's geom 0
            outward = np.where(first[:, None], 1.0, -1.0) * p["contact_normal"][i][on_link]
            mine = link_of_taxel == link
            facing, nearest = taxel_cover(p["contact_pos"][i][on_link], outward, p["taxel_pos"][i][mine],
                                          p["taxel_normal"][i][mine])  # fmt: skip
            target = int(state.pipeline_state.target[i])
            speed = float(np.linalg.norm(act[i, :3]))  # the commanded translation, its direction below
            into = outward @ (act[i, :3] / speed) if speed > 1e-3 else np.full(len(outward), np.nan)
            columns = (p["contact_geom"][i][on_link], first, p["contact_force"][i][on_link], facing, nearest,
                       p["contact_dist"][i][on_link], into)  # fmt: skip
            others = [{"geom": geom_names[int(g[1] if f0 else g[0])], "force_n": round(float(f), 1),
                       "facing_taxel_mm": round(1e3 * float(a), 1) if np.isfinite(a) else None,
                       "nearest_taxel_mm": round(1e3 * float(b), 1), "depth_mm": round(-1e3 * float(dd), 2),
                       "travel_cos": round(float(c), 2) if np.isfinite(c) else None}
                      for g, f0, f, a, b, dd, c in zip(*columns, strict=True)]  # fmt: skip
            others = sorted(others, key=lambda c: -c["force_n"])[:6]
            top = others[0] if others else None
            side = None if top is None else (
                "taxelled" if top["facing_taxel_mm"] is not None and top["facing_taxel_mm"] <= TAXELLED_MM
                else "untaxelled")  # fmt: skip
            h = list(h)
            knobs = [int(x) for x in jax.device_get((hstate.explore_steps[i], hstate.probes[i]))]
            row = {"episode": int(i), "target": objects[target], "step": t + 1,
                   "rules": [r for r in SAFETY_RULES if m[f"safety_{r}"][i] > 0],
                   "link": hand_lib.HAND_BODIES[link], "contacts": others, "side": side,
                   "met": None if top is None else met(top["geom"], objects, target),
                   "motion": [motion(s["phase"], s["timer"], *knobs) for s in h], "rotate": h[-1]["rotate"],
                   "force_n": [round(float(s["link_force"][link]), 1) for s in h],
                   "taxel_sum": [round(float(s["taxel_sum"][link]), 3) for s in h],
                   "taxel_max": [round(float(s["taxel_max"][link]), 3) for s in h],
                   "ee_z": [round(s["ee_z"], 3) for s in h], "phase": [s["phase"] for s in h],
                   "deflection_mm": [round(1e3 * s["deflection"], 2) for s in h],
                   "timer": [s["timer"] for s in h], "hand": h[-1]["hand"], "translate": h[-1]["translate"],
                   "hand_before": [s["hand"][0] for s in h]}  # fmt: skip
            if lab is not None:  # what the teacher would have done on the same steps
                row |= {"label_hand": h[-1]["label"][6:], "label_translate": h[-1]["label"][:3],
                        "label_hand_before": [s["label"][6] for s in h],
                        "translate_z": [s["translate"][2] for s in h],
                        "label_translate_z": [s["label"][2] for s in h]}  # fmt: skip
            emit_row(row)

    return on_step


def summarise(path: str, out: str | None) -> None:
    """One `stop_summary` row per run of a rows file (the runs told apart by commit, set, seed, batch,
    steps, student, guard_set), for the force stops it traced. The row carries the run's device and
    commit (where the episodes were measured) and `analysed_commit`, this code's."""
    from _common import commit

    analysed = commit()
    run = ("commit", "set", "seed", "batch", "steps", "student", "guard_set")
    runs = collections.defaultdict(list)
    with open(path) as f:
        for line in f:
            r = json.loads(line)
            if r.get("metric") != "link_force_n" or "side" not in r:  # rows before taxel_cover cannot be read
                continue
            runs[tuple(json.dumps(r.get(k)) for k in run)].append(r)
    if not runs:
        raise SystemExit(f"{path}: no safety stop rows with where they came (`side`) to summarise")
    for rows in runs.values():
        first = rows[0]
        keep = {k: first[k] for k in ("seed", "steps", "config", "set", "student", "guard_set") if k in first}
        measured = dict(device=first["device"], commit=first["commit"], jax=first["jax"], analysed_commit=analysed)
        emit("safety_stops", "stop_summary", len(rows), "episodes", out, batch=first["batch"], **keep, **measured,
             **stop_summary(rows))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="experiment_smoke")
    ap.add_argument("--set", default="", help="JSON overrides of the experiment config")
    ap.add_argument("--student", default="", help="a tactful distill run folder: trace its student's evaluation")
    ap.add_argument("--randomised", action="store_true", help="(--student) with the sensor randomisation")
    ap.add_argument("--guard", action="store_true", help="(--student) with the contact reflexes (distill.GuardConfig)")
    ap.add_argument("--guard-set", default="", help="(--student) the guard with these GuardConfig fields (JSON)")
    ap.add_argument("--envs", type=int, default=0)
    ap.add_argument("--steps", type=int, default=0)
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--window", type=int, default=30, help="steps before a stop to keep")
    ap.add_argument("--out", default=None)
    ap.add_argument("--summarise", default="", help="a rows file: write each run's stop_summary row, run nothing")
    args = ap.parse_args()
    if args.summarise:
        summarise(args.summarise, args.out)
        return
    if args.window < 1:
        raise SystemExit("--window must be >= 1")
    if (args.randomised or args.guard or args.guard_set) and not args.student:
        raise SystemExit("--randomised, --guard and --guard-set apply to --student (the heuristic's evaluation has "
                         "none)")  # fmt: skip
    import jax

    rows = []
    if args.student:
        from pathlib import Path

        from tactful_jax import checkpoints
        from tactful_jax.agents import distill as ds
        from tactful_jax.agents.guard import guard_from_json
        from tactful_jax.cli.deploy import heuristic_taught_rollout

        run = Path(args.student)
        guard = guard_from_json(args.guard_set) if args.guard_set else args.guard
        _, env, rollout, student, params, tstate, dcfg = heuristic_taught_rollout(run, args.envs, args.randomised,
                                                                                  guard)  # fmt: skip
        envs = args.envs or dcfg.eval_envs
        steps = args.steps or env.config.horizon
        fields = dict(student=str(run), rounds=checkpoints.latest_step(run / "checkpoint"),
                      sensor_randomisation=args.randomised, guard=student.guard is not None,
                      guard_set=json.loads(args.guard_set or "null"))  # fmt: skip
    else:
        from tactful_jax.agents.rollout import run_episodes
        from tactful_jax.cli.learn import HEURISTIC, load_policy

        ns = argparse.Namespace(config=args.config, set=args.set, objects=None, cache_dir="")
        exp, env, policy, pstate, _ = load_policy(HEURISTIC, ns)
        envs, steps = args.envs or exp.eval_envs, args.steps or exp.eval_steps
        fields = dict(config=args.config, set=args.set or None)

    def emit_row(row):  # written as it happens: a run cut short keeps the stops it saw
        rows.append(row)
        emit("safety_stops", "link_force_n", row["force_n"][-1], "N", args.out, batch=envs, seed=args.seed,
             steps=steps, **fields, **row)  # fmt: skip

    samples, endings = [], {}
    on_step = make_tracer(env, args.window, emit_row, samples, endings)
    if args.student:

        def hook(t, carry, rec):  # carry: (env state, teacher state, ..., finished, ...) after step t
            on_step(t, carry[0], carry[1], rec["action"], carry[5], rec["label"])

        ds.run_round(rollout, params, tstate, 0.0, steps, jax.random.PRNGKey(args.seed), record=False, on_step=hook)
    else:
        run_episodes(env, policy, pstate, envs, steps, jax.random.PRNGKey(args.seed), on_step=on_step)
    # the run's count, once it has ended (a run cut short has only its stops' rows)
    emit("safety_stops", "stopped_episodes", len(rows), "episodes", args.out, batch=envs, seed=args.seed, steps=steps,
         **fields)  # fmt: skip
    emit("safety_stops", "stop_summary", len(rows), "episodes", args.out, batch=envs, seed=args.seed, steps=steps,
         **stop_summary(rows), **fields)  # fmt: skip
    # what the force stops were: the motion at the stop, the side of the link the force came on (its largest
    # contact's), what that contact met
    causes = collections.Counter((r["motion"][-1], r["side"], r["met"]) for r in rows if "force" in r["rules"])
    for (how, side, what), n in sorted(causes.items(), key=lambda kv: (-kv[1], str(kv[0]))):
        emit("safety_stops", "stop_causes", n, "episodes", args.out, batch=envs, seed=args.seed, steps=steps,
             motion=how, side=side, met=what, taxelled_mm=TAXELLED_MM, **fields)  # fmt: skip
    # how the episodes that ended did (the rest ran all `steps`)
    for name in (*ENDINGS, "none"):
        ended = sorted(t for t, how in endings.values() if how == name)
        if ended:
            emit("safety_stops", "ended_episodes", len(ended), "episodes", args.out, batch=envs, seed=args.seed,
                 steps=steps, outcome=name, end_steps=ended, **fields)  # fmt: skip
    # How far the hand is pushed off its commanded pose (what `heuristic.deflect_backoff_m` reads),
    # by the largest link force of the step: free (under 1 N), in contact, pressing (over 20 N).
    import numpy as np

    d, f = np.asarray(samples).reshape(-1, 2).T
    for name, sel in (("free", f < 1.0), ("contact", (f >= 1.0) & (f <= 20.0)), ("pressing", f > 20.0)):
        for stat, q in (("median", 50), ("p99", 99), ("max", 100)):
            value = float(np.percentile(d[sel], q)) * 1e3 if sel.any() else None
            emit("safety_stops", "deflection_mm", value, "mm", args.out, batch=envs, seed=args.seed, steps=steps,
                 link_force=name, stat=stat, scene_steps=int(sel.sum()), **fields)  # fmt: skip


if __name__ == "__main__":
    main()
