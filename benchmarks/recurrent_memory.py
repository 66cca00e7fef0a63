"""How far back the recurrent student's fit learns to remember, by backpropagation window.

A synthetic teacher with a timer, like the heuristic's probe timer: a one-step pulse in input 0 at
a random step, after which action 0 is +0.8 for `--hold` steps and -0.8 otherwise (before the
pulse too). No window of frames shows it once the pulse is past; the GRU must count. The student
(`agents.distill`, the real input size and fit) is fitted by `distill.fit` over `--episodes`
episodes with `sequence` = each of `--sequence` (the episode's length: whole-episode
backpropagation; shorter: truncated pieces with the state carried across), then scored on
held-out episodes from the zero state.

With `--memory`, the student also predicts the teacher's memory (`StudentConfig.memory_targets`,
as the heuristic's `memory_features` are for the real teacher): 2 values a step, whether the hold
runs and how far into it the timer is ((t - pulse) / hold, 0 outside it). Method names then end
in `_memory`.

Metrics: recurrent_hold_sign_error (held-out steps whose action has the wrong sign),
recurrent_hold_mse (held-out imitation MSE over the 12 actions). CPU:

  python benchmarks/recurrent_memory.py --sequence 240 40 --out benchmarks/results/recurrent_memory.jsonl
  python benchmarks/recurrent_memory.py --steps 1000 --hold 480 --sequence 50 --memory --out ...
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit  # noqa: E402


def episodes(n: int, steps: int, hold: int, size: int, seed: int, memory: bool = False):
    """(inputs, labels [n, steps, 12 (+ 2 memory targets)], mask) of n episodes."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, steps, size), np.float32)
    y = np.zeros((n, steps, 14 if memory else 12), np.float32)
    t0 = rng.integers(10, steps - hold - 10, n)
    x[np.arange(n), t0, 0] = 1.0
    t = np.arange(steps)[None]
    held = (t >= t0[:, None]) & (t < t0[:, None] + hold)
    y[..., 0] = np.where(held, 0.8, -0.8)
    if memory:
        y[..., 12] = held
        y[..., 13] = np.where(held, (t - t0[:, None]) / hold, 0.0)
    return x, y, np.ones((n, steps), bool)


def main() -> None:
    from tactful_jax.agents import distill as ds

    ap = argparse.ArgumentParser()
    ap.add_argument("--sequence", type=int, nargs="+", default=[240, 40])
    ap.add_argument("--steps", type=int, default=240)
    ap.add_argument("--hold", type=int, default=80)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--units", type=int, default=32, help="GRU units (and the one hidden layer's width)")
    ap.add_argument("--epochs", type=int, default=150)
    ap.add_argument("--memory", action="store_true", help="also fit the timer's state (memory_targets 2)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.steps < args.hold + 30:
        raise SystemExit(f"--steps {args.steps} leaves no room for a pulse and a {args.hold}-step hold")
    for seq in args.sequence:
        cfg = ds.StudentConfig(frames=1, hidden=(args.units,), recurrent=args.units, sequence=seq,
                               memory_targets=2 if args.memory else 0)  # fmt: skip
        f = cfg.cloud_features
        student = ds.Student(cfg, np.zeros((3, f), np.float32), np.zeros(f, np.float32), np.zeros(3), np.ones(3), 16)
        x, y, m = episodes(args.episodes, args.steps, args.hold, student.input_size, 0, args.memory)
        xt, yt, mt = episodes(32, args.steps, args.hold, student.input_size, 1, args.memory)
        params = ds.init_params(student, jax.random.PRNGKey(0))
        # 16 episodes an update at every window (batch_size / sequence episodes)
        dcfg = ds.DistillConfig(student=cfg, epochs=args.epochs, batch_size=16 * seq, learning_rate=3e-3)
        t0 = time.perf_counter()
        params, train_loss = ds.fit(params, x, y, dcfg, jax.random.PRNGKey(1), m)
        seconds = time.perf_counter() - t0
        a, _ = ds.apply_sequence(params, jnp.asarray(xt), jnp.zeros((len(xt), args.units)))
        wrong = float(np.mean(np.sign(np.asarray(a)[..., 0]) != np.sign(yt[..., 0])))
        method = f"sequence_{seq}" + ("_memory" if args.memory else "")
        fields = dict(method=method, sequence=seq, steps=args.steps, hold=args.hold,
                      episodes=args.episodes, units=args.units, epochs=args.epochs, batch=16,
                      memory_targets=cfg.memory_targets, train_loss=round(train_loss, 6),
                      fit_s=round(seconds, 1))  # fmt: skip
        emit("recurrent_memory", "recurrent_hold_sign_error", wrong, "fraction", args.out, **fields)
        emit("recurrent_memory", "recurrent_hold_mse", ds.imitation_loss(params, xt, yt, mt), "mse", args.out,
             **fields)  # fmt: skip
        if args.memory:
            emit("recurrent_memory", "recurrent_memory_mse", ds.memory_loss(params, xt, yt, mt), "mse", args.out,
                 **fields)  # fmt: skip


if __name__ == "__main__":
    main()
