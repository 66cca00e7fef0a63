"""How long a PPO run took to reach a success rate on its own training episodes
(`tactful_jax.agents.ppo.minutes_to_target` over the run's metrics.jsonl), and its whole length.

  python benchmarks/train_time.py --run runs/ours/ppo --method ours --target 0.77 --out r.jsonl

Rows: `train_minutes_to_target` (only when the target was reached: the wall time of the run's
training commands up to that update, compiles and restarts included), `train_success_trailing_best`
(the best trailing success, where at least `--window` episodes had ended) and `train_minutes` (the
whole run). The success is the training episodes' (sampled actions), not an evaluation's; the
paper's 77 % is the default target. `device` is the training's (from its records).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True, help="a `tactful train` run folder (metrics.jsonl, experiment.json)")
    ap.add_argument("--method", default="ours")
    ap.add_argument("--target", type=float, default=0.77, help="success rate (the paper's Ours: 0.77)")
    ap.add_argument("--window", type=int, default=100, help="ended episodes pooled for the trailing success")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from tactful_jax.agents.ppo import minutes_to_target
    from tactful_jax.viz import plots

    records = plots.read_jsonl(os.path.join(args.run, "metrics.jsonl"))
    exp_path = os.path.join(args.run, "experiment.json")
    if not os.path.isfile(exp_path):
        raise SystemExit(f"{args.run} is not a training run (no experiment.json)")
    ppo = json.load(open(exp_path))["ppo"]
    got = minutes_to_target(records, args.target, args.window)
    devices = sorted({r["device"] for r in records if "device" in r})
    fields = dict(method=args.method, batch=ppo["num_envs"], device=" + ".join(devices) or "unknown",
                  target=args.target, window=args.window, updates=got["updates"],
                  env_steps=records[-1].get("env_steps"), run=args.run)  # fmt: skip
    if got["minutes"] is not None:
        emit("train_time", "train_minutes_to_target", got["minutes"], "min", args.out, update=got["update"],
             success=got["success"], **fields)  # fmt: skip
    if got["best"] is not None:
        emit("train_time", "train_success_trailing_best", got["best"], "fraction", args.out,
             update=got["best_update"], **fields)  # fmt: skip
    emit("train_time", "train_minutes", got["minutes_total"], "min", args.out, reached=got["minutes"] is not None,
         **fields)  # fmt: skip


if __name__ == "__main__":
    main()
