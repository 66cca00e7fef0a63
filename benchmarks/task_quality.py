"""Table I rows: per target object, success rate, Chamfer-L2 mean and std, Init delta, for one
method (the heuristic, a BC folder or a PPO run), from `tactful eval`.

  python benchmarks/task_quality.py --run heuristic --config experiment_paper --envs 768 --steps 2000 --out r.jsonl
  python benchmarks/task_quality.py --run heuristic --config experiment_smoke --envs 4 --steps 20      # CPU
  python benchmarks/task_quality.py --run heuristic --config experiment_paper --objects sphere bottle torus ...
  python benchmarks/task_quality.py --run heuristic --config experiment_paper --envs 128 --steps 2000 \
      --sweep '[{"explore_steps": 480}, {"stall_steps": 80}]' --out r.jsonl   # three tunings, the same scenes
  python benchmarks/task_quality.py --run heuristic --config experiment_paper_static --envs 112 --steps 2000 \
      --repeats 3 --eval-out D --out r.jsonl   # the heuristic three times over (benchmarks/repeat_runs.py --dir D)

Rows name the bin's objects (`bin`), whether the target is a held-out object (`held_out`) and whether
the policy acted through the contact guard (`guard`: the evaluated experiment's `guard.enabled`; rows
before 86b7039 do not say, and their runs' `experiment.json` does). Rows from 08b16da on also say how
often the horizon ended an episode (`timeout_rate`, with `untouched_rate`: of all the episodes, those
that timed out with no point ever stored on the target), how often the target was touched at all
(`target_touched_rate`, with the median step of its first point) and the mean lowest target Chamfer
of the touched episodes (`chamfer_min_m`): a time-out that never found the target told from one that
did not cover it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402


def _experiment(args):
    """The evaluated experiment (the run's, or --config/--set for the heuristic) and its task's config."""
    from tactful_jax.cli.config import load_config
    from tactful_jax.cli.learn import run_experiment

    exp = run_experiment(args.run, args)[0]
    return exp, load_config(exp.task)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", default="heuristic", help="'heuristic', a BC folder or a training run")
    ap.add_argument("--method", default="ours", help="label of a run (heuristic labels itself)")
    ap.add_argument("--config", default="experiment_smoke")
    ap.add_argument("--set", default="", help="JSON overrides of the experiment config")
    ap.add_argument("--envs", type=int, default=0)
    ap.add_argument("--steps", type=int, default=0)
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--objects", nargs="+", default=None, help="the bin's objects (default: the run's task's)")
    ap.add_argument("--sweep", default="", help="heuristic tunings besides the experiment's, on the same scenes in "
                    "one rollout (tactful eval --sweep): a JSON list of heuristic overrides")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=1, help="each method this many times over on the same scenes in "
                    "that rollout (tactful eval --repeats)")  # fmt: skip
    ap.add_argument("--eval-out", default="", help="keep eval's tables and plots here (default: a temporary folder)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from tactful_jax.cli.main import main as tactful
    from tactful_jax.envs.bin_search import SAFETY_RULES

    folder = args.eval_out or tempfile.mkdtemp(prefix="eval_")
    cmd = ["eval", "--run", args.run, "--method", args.method, "--config", args.config, "--envs", str(args.envs),
           "--steps", str(args.steps), "--seed", str(args.seed), "--out", folder]  # fmt: skip
    if args.set:
        cmd += ["--set", args.set]
    if args.objects:
        cmd += ["--objects", *args.objects]
    if args.sweep:
        cmd += ["--sweep", args.sweep]
    if args.repeats != 1:
        cmd += ["--repeats", str(args.repeats)]
    t0 = time.perf_counter()
    if tactful(cmd) != 0:
        raise SystemExit("eval failed")
    minutes = round((time.perf_counter() - t0) / 60, 2)
    paths = sorted(p for p in os.listdir(folder) if p.startswith("eval_") and p.endswith(".json"))
    want = (1 + (len(json.loads(args.sweep)) if args.sweep else 0)) * args.repeats
    if len(paths) != want:
        raise SystemExit(f"{folder} holds {len(paths)} evaluation tables ({paths}), this evaluation made {want}: "
                         "give --eval-out a fresh folder")  # fmt: skip
    exp, task = _experiment(args)
    scoring = "per_object" if task.per_object else "whole_cloud"
    # a sweep's methods were evaluated together: each row names them all (the same scenes, one rollout)
    sweep = {"sweep": [p[len("eval_") : -len(".json")] for p in paths]} if len(paths) > 1 else {}
    for r in [r for p in paths for r in json.load(open(os.path.join(folder, p)))]:
        fields = dict(method=r["method"], object=r["object"], batch=r["episodes"], config=args.config,
                      steps=args.steps or None, seed=args.seed, eval_minutes=minutes, set=args.set or None,
                      scoring=scoring, bin=r["bin"], held_out=r["held_out"], guard=bool(exp.guard.enabled),
                      **sweep)  # fmt: skip
        emit("task_quality", "success_rate", r["success_rate"], "fraction", args.out, **fields)
        emit("task_quality", "chamfer_m", r["chamfer_m"], "m", args.out, std=r["chamfer_std_m"], **fields)
        emit("task_quality", "init_distance_m", r["init_distance_m"], "m", args.out, **fields)
        emit("task_quality", "failure_rate", r["failure_rate"], "fraction", args.out,
             misidentified_rate=r["misidentified_rate"], safety_rate=r["safety_rate"],
             **{f"safety_{k}_rate": r[f"safety_{k}_rate"] for k in SAFETY_RULES}, **fields)  # fmt: skip
        emit("task_quality", "episode_steps", r["steps_mean"], "steps", args.out, **fields)
        emit("task_quality", "timeout_rate", r["timeout_rate"], "fraction", args.out,
             untouched_rate=r.get("timeout_untouched_rate"), **fields)  # fmt: skip
        if "target_touched_rate" in r:  # how the target was reached (the evaluation's per-step Chamfer)
            emit("task_quality", "target_touched_rate", r["target_touched_rate"], "fraction", args.out,
                 first_point_step_median=r["first_target_point_step_median"], **fields)  # fmt: skip
            emit("task_quality", "chamfer_min_m", r["chamfer_min_m"], "m", args.out, **fields)
        if r.get("target_moved_m_median") is not None:  # how far the target was pushed, rolled or tipped
            emit("task_quality", "target_moved_m", r["target_moved_m_median"], "m", args.out, stat="median", **fields)


if __name__ == "__main__":
    main()
