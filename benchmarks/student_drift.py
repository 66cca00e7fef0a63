"""Where a distilled student departs from its teacher, step by step of the episode.

For a `tactful distill` run (heuristic-taught), two rollouts on the same scenes: the teacher
driving (the states round 0 fits on) and the student driving (the states it meets alone), with the
teacher labelling every step. On each, the student's network output from the zero state (its
unguarded action) against the label, per bucket of episode steps: `action_mse` (the 12 actions'
MSE, as the fit's loss) and `translation_gain` (least-squares scale g with student ~ g x label over
the translation's three components: 1 follows the teacher's speed, 0.5 moves at half of it) with
`label_speed` (the label's mean translation norm) beside it.

  python benchmarks/student_drift.py --run benchmarks/results/raw_distill_h200_b37b641 --envs 4 --steps 40
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from _common import emit  # noqa: E402

EDGES = (0, 10, 20, 50, 100, 200, 500, 1000, 2000)
"""Bucket edges in episode steps: [0, 10), [10, 20), ..."""


def drift_rows(student: np.ndarray, label: np.ndarray, mask: np.ndarray, edges=EDGES) -> list[dict]:
    """Per bucket [lo, hi) of steps with samples: {steps: [lo, hi), samples, action_mse,
    translation_gain (None where the label does not translate), label_speed}. student, label
    [S, T, 12]; mask [S, T] (the scene still ran)."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = np.asarray(mask[:, lo:hi], bool)
        if not m.any():
            continue
        s, y = student[:, lo:hi][m], label[:, lo:hi][m]  # [N, 12]
        yy = float(np.sum(y[:, :3] ** 2))
        rows.append({"steps": [lo, hi], "samples": int(m.sum()), "action_mse": float(np.mean((s - y) ** 2)),
                     "translation_gain": float(np.sum(s[:, :3] * y[:, :3]) / yy) if yy > 0 else None,
                     "label_speed": float(np.mean(np.linalg.norm(y[:, :3], axis=-1)))})  # fmt: skip
    return rows


def network_outputs(params, x):
    """The student's unguarded actions [S, T, 12] on inputs x [S, T, input] from the zero state."""
    import jax.numpy as jnp

    from tactful_jax.agents import distill as ds

    a, _ = ds.apply_sequence(params, jnp.asarray(x), jnp.zeros((x.shape[0], params["gru"]["gru_wh"].shape[0])))
    return np.asarray(a)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True, help="a heuristic-taught tactful distill run folder")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--randomised", action="store_true", help="with the sensor randomisation (and latency)")
    ap.add_argument("--guard", action="store_true", help="the student drives with the contact reflexes")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import time
    from pathlib import Path

    import jax

    from tactful_jax import checkpoints
    from tactful_jax.agents import distill as ds
    from tactful_jax.cli.deploy import heuristic_taught_rollout

    run = Path(args.run)
    _, env, rollout, student, params, tstate, _ = heuristic_taught_rollout(run, args.envs, args.randomised, args.guard)
    if not ds.recurrent(params):
        raise SystemExit(f"{run}: a feed-forward student's samples are not whole episodes; this traces recurrent ones")
    if args.steps > env.config.horizon:
        raise SystemExit(f"--steps {args.steps} is past the task's horizon ({env.config.horizon})")
    fields = dict(student=str(run), rounds=checkpoints.latest_step(run / "checkpoint"), seed=args.seed,
                  sensor_randomisation=args.randomised, guard=student.guard is not None)  # fmt: skip
    for driver, beta in (("teacher", 1.0), ("student", 0.0)):
        t0 = time.perf_counter()
        x, y, m, _ = ds.run_round(rollout, params, tstate, beta, args.steps, jax.random.PRNGKey(args.seed))
        a = network_outputs(params, x)
        seconds = round(time.perf_counter() - t0, 1)
        for row in drift_rows(a, y[..., :12], m):
            steps = row.pop("steps")
            for metric, unit in (("action_mse", "mse"), ("translation_gain", "ratio"), ("label_speed", "fraction")):
                emit("student_drift", metric, row[metric], unit, args.out, batch=args.envs, driver=driver, steps=steps,
                     samples=row["samples"], episode_steps=args.steps, seconds=seconds, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
