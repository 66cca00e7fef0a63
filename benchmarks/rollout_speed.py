"""Seconds a step of a distill run's DAgger rollout (the heuristic teacher beside its student),
stepped one host round trip a step (`run_round(chunk=1)`) against in chunks of one compiled scan
(`chunk=K`): the evaluation (record=False: only whether episodes ended comes back) and the
recording round (every step's inputs and labels come back).

Each chunk size's first call compiles (timed as `compile_s`, with its steps); the next two are
timed warm. The scenes are the student driving (beta 0), the evaluation's.

  python benchmarks/rollout_speed.py --run benchmarks/results/raw_distill_h200_cd58f1b_epochs120 --envs 256 --steps 100
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True, help="a heuristic-taught tactful distill run folder")
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--chunks", type=int, nargs="+", default=[1, 50])
    ap.add_argument("--guard", action="store_true", help="the student drives with the contact reflexes")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from pathlib import Path

    import jax

    from tactful_jax.agents import distill as ds
    from tactful_jax.agents.rollout import chunk_sizes
    from tactful_jax.cli.deploy import heuristic_taught_rollout

    run = Path(args.run)
    _, env, rollout, student, params, tstate, _ = heuristic_taught_rollout(run, args.envs, False, args.guard)
    key = jax.random.PRNGKey(args.seed)
    fields = dict(student=str(run), guard=student.guard is not None, steps=args.steps, seed=args.seed)
    for chunk in args.chunks:
        size = chunk_sizes(args.steps, chunk)[0]
        for call, record in (("compile", False), ("evaluation", False), ("recording", True)):
            t0 = time.perf_counter()
            ds.run_round(rollout, params, tstate, 0.0, args.steps, key, record=record, chunk=chunk)
            s = time.perf_counter() - t0
            if call == "compile":
                emit("rollout_speed", "compile_s", round(s, 2), "s", args.out, batch=args.envs, chunk=size, **fields)
            else:
                emit("rollout_speed", "step_ms", round(1e3 * s / args.steps, 3), "ms", args.out, batch=args.envs,
                     chunk=size, method=call, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
