"""Seconds one DAgger fit update of the recurrent student takes (`distill.fit`, the real input size).

A GPU call's time limit decides how many epochs a round's fit can run: this times the update of
`configs/distill_recurrent_long.json`'s student (newest frame, hidden 256 x 256, GRU 128, 16
teacher-memory targets, backpropagation over whole 2000-step episodes, 16 episodes an update) on
random episodes. Three fits: of 1 epoch (compiling its update), of 1 epoch again and of
`--epochs` epochs (their updates found in JAX's caches): the last two's difference over the
updates it adds is the time an update takes, the first's excess over the second its compile.

Metrics: fit_update_s (batch: episodes an update), fit_compile_s.

  python benchmarks/distill_fit_speed.py --out benchmarks/results/distill_fit_speed.jsonl
  python benchmarks/distill_fit_speed.py --steps 200 --sequence 200 --hidden 64 --recurrent 32 --epochs 20  # CPU
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit  # noqa: E402


def main() -> None:
    from tactful_jax.agents import distill as ds

    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--sequence", type=int, default=2000)
    ap.add_argument("--per-update", type=int, default=16, help="episodes an update (batch_size / sequence)")
    ap.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    ap.add_argument("--recurrent", type=int, default=128)
    ap.add_argument("--memory-targets", type=int, default=16)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.epochs < 2 or args.episodes < args.per_update:
        raise SystemExit("--epochs must be >= 2 and --episodes >= --per-update (an update's episodes)")
    cfg = ds.StudentConfig(frames=1, hidden=tuple(args.hidden), recurrent=args.recurrent, sequence=args.sequence,
                           memory_targets=args.memory_targets)  # fmt: skip
    f = cfg.cloud_features
    student = ds.Student(cfg, np.zeros((3, f), np.float32), np.zeros(f, np.float32), np.zeros(3), np.ones(3), 16)
    rng = np.random.default_rng(0)
    shape = (args.episodes, args.steps)
    x = (0.3 * rng.normal(size=(*shape, student.input_size))).astype(np.float32)
    y = np.tanh(rng.normal(size=(*shape, 12 + args.memory_targets))).astype(np.float32)
    m = np.ones(shape, bool)
    params = ds.init_params(student, jax.random.PRNGKey(0))
    updates = (args.episodes // args.per_update) * math.ceil(args.steps / args.sequence)  # an epoch's
    seconds = []
    for epochs in (1, 1, args.epochs):
        dcfg = ds.DistillConfig(student=cfg, epochs=epochs, batch_size=args.per_update * args.sequence)
        t0 = time.perf_counter()
        jax.block_until_ready(ds.fit(params, x, y, dcfg, jax.random.PRNGKey(1), m)[0])
        seconds.append(time.perf_counter() - t0)
    update_s = (seconds[2] - seconds[1]) / ((args.epochs - 1) * updates)
    fields = dict(batch=args.per_update, episodes=args.episodes, steps=args.steps, sequence=args.sequence,
                  hidden=args.hidden, recurrent=args.recurrent, memory_targets=args.memory_targets,
                  input_size=student.input_size, updates_per_epoch=updates, epochs=args.epochs,
                  fit_s=[round(t, 3) for t in seconds])  # fmt: skip
    emit("distill_fit_speed", "fit_update_s", update_s, "s", args.out, **fields)
    emit("distill_fit_speed", "fit_compile_s", seconds[0] - seconds[1], "s", args.out, **fields)


if __name__ == "__main__":
    main()
