"""Full task step (physics + taxels + point buffer + voxels + Chamfer + observation) vs physics alone.

Metrics: task_steps_per_s, physics_control_steps_per_s (sim.step alone: IK + substeps, same scene),
task_over_physics_ratio (task step time / physics-alone step time), task_compile_s (first call of
the batched task step), and with --parts task_part_ms (`part`: sense = taxels + sensor model +
point buffer + voxels, score = reconstruction and Chamfers, observe = observation history and c_t),
each jitted alone on the same states. The states are fresh resets whose point buffers hold
`--fill` points sampled on the objects' true surfaces (the search over a buffer costs what it holds,
so an empty one would flatter the scoring and sensing).

  python benchmarks/task_speed.py --config smoke --batch 16             # CPU
  python benchmarks/task_speed.py --config paper --batch 1024 4096 8192 # GPU
  python benchmarks/task_speed.py --config paper --batch 4096 --parts --set '{"identify_per_step": 2}'
  python benchmarks/task_speed.py --config paper --batch 4096 --impl warp  # GPU, MuJoCo Warp
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _common import emit, peak_memory_gb, timed  # noqa: E402

from tactful_jax import sim  # noqa: E402
from tactful_jax.cli.config import load_config  # noqa: E402
from tactful_jax.envs import BinSearchEnv  # noqa: E402
from tactful_jax.geometry.transforms import quat_rotate  # noqa: E402


def fill_buffer(env, state, key, n: int):
    """`state` with its point buffer holding n points drawn from the objects' ground-truth surface
    samples at their current poses (and the placeholder c_t pooled over them)."""
    ts = state.pipeline_state
    pos, quat = sim.object_positions(env.scene, ts.sim), sim.object_quats(env.scene, ts.sim)
    world = (quat_rotate(quat[:, None], jnp.asarray(env.gt_points)) + pos[:, None]).reshape(-1, 3)
    pts = world[jax.random.choice(key, world.shape[0], (n,), replace=False)]
    buf = ts.points.replace(points=ts.points.points.at[:n].set(pts), count=jnp.asarray(n, jnp.int32))
    ts = ts.replace(points=buf)
    return state.replace(pipeline_state=env._fold_placeholder(ts) if env.embedder is None else ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="smoke")
    ap.add_argument("--batch", type=int, nargs="+", default=[16])
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", default="{}", help="JSON overrides of the task config")
    ap.add_argument("--parts", action="store_true", help="also time the step's parts alone")
    ap.add_argument("--fill", type=int, default=512, help="points in each scene's buffer when timed")
    ap.add_argument("--impl", choices=("jax", "warp"), default="jax",
                    help="physics under MJX-JAX or MuJoCo Warp (its contact buffer sized for each batch)")  # fmt: skip
    args = ap.parse_args()
    overrides = json.loads(args.set)
    base = load_config(args.config, overrides)
    for b in args.batch:
        scene = dataclasses.replace(base.scene, impl="warp", warp_scenes=b) if args.impl == "warp" else base.scene
        run_batch(BinSearchEnv(dataclasses.replace(base, scene=scene)), b, args, overrides)


def run_batch(env, b: int, args, overrides: dict) -> None:
    reset = jax.jit(jax.vmap(env.reset))
    task_step = jax.jit(jax.vmap(env.step))
    physics_step = jax.jit(jax.vmap(lambda s, a: sim.step(env.scene, s, a)))
    fields = dict(impl=env.config.scene.impl, warp_graph_mode=env.config.scene.warp_graph_mode,
                  config=args.config, history=env.config.history,
                  point_capacity=env.config.point_capacity,
                  gt_points=env.config.gt_points, identify_gt_points=env.config.identify_gt_points,
                  recon_every=env.config.recon_every, per_object=env.config.per_object,
                  identify_per_step=env.config.identify_per_step, chamfer_chunk=env.config.chamfer_chunk,
                  overrides=overrides, fill=args.fill,
                  # with a persistent cache warmed beforehand (task_compile.py), task_compile_s is a load
                  persistent_cache=bool(jax.config.jax_compilation_cache_dir))  # fmt: skip
    most = min(env.config.point_capacity, env.gt_points.shape[0] * env.gt_points.shape[1])
    if not 0 <= args.fill <= most:
        raise SystemExit(f"--fill must be in [0, {most}] (capacity, surface samples), got {args.fill}")
    fill = jax.jit(jax.vmap(lambda st, k: fill_buffer(env, st, k, args.fill)))
    state = reset(jax.random.split(jax.random.PRNGKey(0), b))
    state = fill(state, jax.random.split(jax.random.PRNGKey(2), b))
    action = jnp.zeros((b, 12)).at[:, 2].set(-0.5)
    compile_s, t_task, _ = timed(task_step, state, action, repeats=5)
    emit("task_speed", "task_compile_s", round(compile_s, 2), "s", args.out, batch=b, **fields)
    _, t_phys, _ = timed(physics_step, state.pipeline_state.sim, action, repeats=5)
    emit("task_speed", "task_steps_per_s", round(b / t_task), "steps/s", args.out, batch=b, **fields)
    emit("task_speed", "physics_control_steps_per_s", round(b / t_phys), "steps/s", args.out, batch=b, **fields)
    emit("task_speed", "task_over_physics_ratio", round(t_task / t_phys, 3), "ratio", args.out, batch=b,
         task_ms=round(t_task * 1e3, 3), physics_ms=round(t_phys * 1e3, 3), **fields)  # fmt: skip
    if args.parts:
        ts = state.pipeline_state
        keys = jax.random.split(jax.random.PRNGKey(1), b)
        sense = jax.jit(jax.vmap(env._sense_and_accumulate))
        sensed = sense(ts)
        parts = {
            "sense": (sense, (ts,)),
            "score": (jax.jit(jax.vmap(env._chamfers)), (ts, keys)),
            # on the sensed state: its new points are pooled into the placeholder c_t
            "observe": (
                jax.jit(jax.vmap(lambda t, c: env._obs(env._push_observation(t, c)))),
                (sensed[0], sensed[3]),
            ),  # fmt: skip
        }
        for part, (fn, part_args) in parts.items():
            _, t_part, _ = timed(fn, *part_args, repeats=5)
            emit("task_speed", "task_part_ms", round(t_part * 1e3, 3), "ms", args.out, batch=b, part=part,
                 fraction_of_physics=round(t_part / t_phys, 3), **fields)  # fmt: skip
    if jax.devices()[0].platform != "cpu":
        emit("task_speed", "gpu_memory_gb", round(peak_memory_gb() or float("nan"), 3), "GiB", args.out,
             batch=b, **fields)  # fmt: skip


if __name__ == "__main__":
    main()
