"""Student vs teacher after DAgger: success and Chamfer with and without sensor randomisation.

Runs `tactful distill` and turns its distill_eval.json into result rows (metrics success_rate,
chamfer_m per method; student_success_ratio = student / teacher success, null when the teacher
never succeeds) plus the final imitation loss.

  python benchmarks/distill_quality.py --teacher heuristic --config experiment_smoke --distill-config distill_smoke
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
    args = ap.parse_args()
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
        for metric, unit in (("success_rate", "fraction"), ("chamfer_m", "m")):
            emit("distill_quality", metric, r[metric], unit, args.out, method=r["method"], sensor_randomisation=sr,
                 batch=r["episodes"], steps=r["steps"], **fields)  # fmt: skip
    emit("distill_quality", "imitation_mse", round(log[-1]["train_loss"], 5), "mse", args.out, method="student",
         **fields)  # fmt: skip


if __name__ == "__main__":
    main()
