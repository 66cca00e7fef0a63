"""Student vs teacher after DAgger: success and Chamfer with and without sensor randomisation.

Runs `tactful distill` and turns its distill_eval.json into result rows (metrics success_rate,
chamfer_m per method; student_success_ratio = student / teacher success, null when the teacher
never succeeds) plus the final imitation loss.

  python benchmarks/distill_quality.py --teacher heuristic --config experiment_smoke --distill-config distill_smoke

`--evaluate RUN` evaluates a finished (or cut-off) distill run's newest student instead, and its
heuristic teacher on the same scenes, here, on `--eval-envs` scenes (e.g. a GPU run's folder
brought back, on a CPU): rows success_rate and chamfer_m per method, and the ratio when both ran.

  python benchmarks/distill_quality.py --evaluate runs/distill_gpu_recurrent --eval-envs 8 --methods student teacher
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--teacher", default="heuristic")
    ap.add_argument("--config", default="experiment_smoke")
    ap.add_argument("--distill-config", default="distill_smoke")
    ap.add_argument("--distill-set", default="")
    ap.add_argument("--set", default="", help="JSON overrides of the experiment config (e.g. its task)")
    ap.add_argument("--run", default="", help="keep the distill run here (default: a temporary folder)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--evaluate", default="", help="a distill run folder: evaluate its student (no DAgger)")
    ap.add_argument("--eval-envs", type=int, default=8)
    ap.add_argument("--eval-steps", type=int, default=0, help="0: the task's horizon")
    ap.add_argument("--methods", nargs="+", choices=["student", "teacher"], default=["student", "teacher"])
    ap.add_argument("--randomised", action="store_true", help="with the sensor randomisation (and latency)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--run-label", default="", help="where the evaluated run was trained (free text, kept in rows)")
    ap.add_argument("--guard", action="store_true",
                    help="(--evaluate) the student with the contact reflexes (distill.GuardConfig)")  # fmt: skip
    ap.add_argument(
        "--guard-set", default="", help="(--evaluate) the guard with these GuardConfig fields (JSON; implies --guard)"
    )
    args = ap.parse_args()
    if args.evaluate:
        return evaluate_run(args)
    if args.guard or args.guard_set:
        raise SystemExit('--guard and --guard-set apply to --evaluate (a new run takes --distill-set \'{"student": '
                         '{"guard": {"enabled": true}}}\')')  # fmt: skip
    from tactful_jax.cli.config import load_config
    from tactful_jax.cli.main import main as tactful

    run = args.run or tempfile.mkdtemp(prefix="distill_")
    cmd = ["distill", "--teacher", args.teacher, "--config", args.config, "--distill-config", args.distill_config,
           "--out", run] + (["--distill-set", args.distill_set] if args.distill_set else [])  # fmt: skip
    cmd += ["--set", args.set] if args.set else []
    if tactful(cmd) != 0:
        raise SystemExit("distill failed")
    rows = json.load(open(os.path.join(run, "distill_eval.json")))
    log = [json.loads(x) for x in open(os.path.join(run, "distill_metrics.jsonl"))]
    task = json.load(open(os.path.join(run, "experiment.json")))["task"]
    fields = dict(teacher=args.teacher, config=args.config, distill_config=args.distill_config,
                  distill_set=json.loads(args.distill_set or "{}"), experiment_set=json.loads(args.set or "{}"),
                  task=task, impl=load_config(task).scene.impl, rounds=len(log),
                  samples=log[-1]["samples"])  # fmt: skip
    for r in rows:
        sr = r["sensor_randomisation"]
        if r.get("metric") == "student_success_ratio":
            emit("distill_quality", "student_success_ratio", r["value"], "ratio", args.out, method="student",
                 sensor_randomisation=sr, teacher_success_rate=r["teacher_success_rate"], batch=r["episodes"],
                 steps=r["steps"], **fields)  # fmt: skip
            continue
        # an evaluation kept from an earlier call (compare's parts) names the code and device it ran on
        measured = {k: r[k] for k in ("measured_commit", "measured_device") if k in r}
        emit_evaluation(r, args.out, method=r["method"], sensor_randomisation=sr, steps=r["steps"], **measured,
                        **fields)  # fmt: skip
    emit("distill_quality", "imitation_mse", round(log[-1]["train_loss"], 5), "mse", args.out, method="student",
         **fields)  # fmt: skip


OUTCOMES = ("misidentified_rate", "safety_rate", "timeout_rate", "unstable_rate", "steps_mean",
            "safety_workspace_rate", "safety_arm_bin_rate", "safety_force_rate")  # fmt: skip
"""How the episodes ended, beside each success row (`distill.episode_summary`; an evaluation kept by
earlier code, such as the cbfc707 teacher's, has none of them and no per-object parts)."""


def emit_evaluation(got: dict, out, **fields) -> None:
    """Rows success_rate and chamfer_m of one evaluation (`distill.evaluate`): over all its episodes
    (batch: their number; with how they ended) and per target object (`object`, batch its episodes)."""
    for part in [got] + got.get("objects", []):
        where = {"object": part["object"]} if "object" in part else {}
        ended = {k: part[k] for k in OUTCOMES if k in part}
        emit("distill_quality", "success_rate", part["success_rate"], "fraction", out, batch=part["episodes"],
             **where, **ended, **fields)  # fmt: skip
        emit("distill_quality", "chamfer_m", part["chamfer_m"], "m", out, batch=part["episodes"], **where, **fields)


def evaluate_run(args) -> None:
    import time
    from pathlib import Path

    import jax

    from tactful_jax import checkpoints
    from tactful_jax.agents import distill as ds
    from tactful_jax.agents.guard import guard_from_json
    from tactful_jax.cli.deploy import heuristic_taught_rollout

    run = Path(args.evaluate)
    guard = guard_from_json(args.guard_set) if args.guard_set else args.guard
    exp, env, rollout, student, params, tstate, _ = heuristic_taught_rollout(run, args.eval_envs, args.randomised,
                                                                              guard)  # fmt: skip
    steps = args.eval_steps or env.config.horizon
    rounds = checkpoints.latest_step(run / "checkpoint")  # the student's step is the rounds it had
    fields = dict(teacher="heuristic", task=exp.task, run_label=args.run_label, rounds=rounds,
                  student=dict(frames=student.config.frames, recurrent=student.config.recurrent),
                  sensor_randomisation=args.randomised, steps=steps, seed=args.seed,
                  guard=student.guard is not None, guard_set=json.loads(args.guard_set or "null"))  # fmt: skip
    success = {}
    for who in args.methods:
        t0 = time.perf_counter()
        got = ds.evaluate(rollout, params, tstate, steps, jax.random.PRNGKey(args.seed), drive_teacher=who == "teacher")
        success[who] = got["success_rate"]
        emit_evaluation(got, args.out, method=who, seconds=round(time.perf_counter() - t0, 1), **fields)
    if len(success) == 2:
        t = success["teacher"]
        emit("distill_quality", "student_success_ratio", success["student"] / t if t > 0 else None, "ratio", args.out,
             method="student", teacher_success_rate=t, batch=args.eval_envs, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
