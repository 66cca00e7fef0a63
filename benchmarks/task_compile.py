"""Compile time of the batched task step and of each of its parts, each in its own process under a
time limit, all at once (compiling is host work: one GPU serves them all; nothing is run).

Metric task_part_compile_s (`part`: physics = sim.step, sense = taxels + sensor + point buffer +
voxels, score = reconstruction and Chamfers, observe = observation history and c_t, step = the whole
env.step; `variant` names the config overrides). A part that does not compile within the limit is
reported with value = the limit and `timed_out: true` (a lower bound).

  python benchmarks/task_compile.py --config smoke --batch 4 --parts score step
  python benchmarks/task_compile.py --config paper --batch 4096 --limit 240 \
      --variant fused '{}' --variant tiled '{"chamfer_chunk": 256}'
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # the processes share one GPU

PARTS = ("physics", "sense", "score", "observe", "step")


def compile_one(config: str, overrides: dict, part: str, batch: int) -> tuple[float, float]:
    """(lower seconds, compile seconds) of one part at `batch` scenes, from abstract inputs."""
    import jax
    import jax.numpy as jnp

    from tactful_jax import sim
    from tactful_jax.cli.config import load_config
    from tactful_jax.envs import BinSearchEnv

    env = BinSearchEnv(load_config(config, overrides))
    keys = jax.ShapeDtypeStruct((batch, 2), jnp.uint32)
    state = jax.eval_shape(jax.vmap(env.reset), keys)
    action = jax.ShapeDtypeStruct((batch, 12), jnp.float32)
    ts = state.pipeline_state
    if part == "physics":
        fn, args = lambda s, a: sim.step(env.scene, s, a), (ts.sim, action)
    elif part == "sense":
        fn, args = env._sense_and_accumulate, (ts,)
    elif part == "score":
        fn, args = env._chamfers, (ts, keys)
    elif part == "observe":
        counts = jax.eval_shape(jax.vmap(env._sense_and_accumulate), ts)[3]
        fn, args = (lambda t, c: env._obs(env._push_observation(t, c))), (ts, counts)
    elif part == "step":
        fn, args = env.step, (state, action)
    else:
        raise ValueError(f"unknown part {part!r}; choose from {PARTS}")
    t0 = time.perf_counter()
    lowered = jax.jit(jax.vmap(fn)).lower(*args)
    t1 = time.perf_counter()
    lowered.compile()
    return t1 - t0, time.perf_counter() - t1


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="smoke")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    ap.add_argument("--variant", nargs=2, action="append", metavar=("NAME", "JSON"),
                    help="config overrides to compile the parts under (repeatable); default: one, {}")  # fmt: skip
    ap.add_argument("--limit", type=float, default=240.0, help="seconds each compile may take")
    ap.add_argument("--only", nargs=2, metavar=("PART", "JSON"), help=argparse.SUPPRESS)  # child process
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.only:
        lower_s, compile_s = compile_one(args.config, json.loads(args.only[1]), args.only[0], args.batch)
        print(json.dumps({"lower_s": lower_s, "compile_s": compile_s}), flush=True)
        return
    from _common import emit

    variants = args.variant or [("default", "{}")]
    env = dict(os.environ)
    jobs = []
    for name, overrides in variants:
        json.loads(overrides)  # a bad variant fails here, before anything starts
        for part in args.parts:
            cmd = [sys.executable, __file__, "--config", args.config, "--batch", str(args.batch),
                   "--only", part, overrides]  # fmt: skip
            jobs.append((name, overrides, part, time.perf_counter(), subprocess.Popen(cmd, stdout=subprocess.PIPE,
                                                                                    text=True, env=env)))  # fmt: skip
    for name, overrides, part, t0, proc in jobs:
        fields = dict(batch=args.batch, config=args.config, part=part, variant=name, overrides=json.loads(overrides))
        try:
            out, _ = proc.communicate(timeout=max(1.0, args.limit - (time.perf_counter() - t0)))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            emit("task_compile", "task_part_compile_s", args.limit, "s", args.out, timed_out=True, **fields)
            continue
        if proc.returncode != 0:
            emit("task_compile", "task_part_compile_s", None, "s", args.out, failed=proc.returncode, **fields)
            continue
        times = json.loads(out.strip().splitlines()[-1])
        emit("task_compile", "task_part_compile_s", round(times["compile_s"], 2), "s", args.out,
             lower_s=round(times["lower_s"], 2), timed_out=False, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
