"""MJX bin-scene speed: batched compile time, physics and control steps per second, memory.

Metrics: cpu_batched_compile_s, cpu_step_ms (CPU), physics_steps_per_s, control_steps_per_s,
gpu_memory_gb (GPU). A control step is IK + `substeps` physics steps (20 Hz policy, 200 Hz physics).
With --stages, physics_stage_ms (`stage`: collision, make_constraint, solve, and the full mjx.step),
each jitted alone and batched on the same states (after 20 control steps pressing down), to show
where a physics step's time goes.

With --impl warp, the scene under MuJoCo Warp (`SceneConfig(impl="warp")`, its contact buffer
sized for each batch; needs warp-lang, the `warp` extra; the GPU machine gets it as
`benchmarks/gpu_warp_parts.sh` says), from the same reset states: mjx.step, a control step's
substeps in one jitted loop and the control step with IK (`impl: "warp"` on its rows);
--warp-graph-mode times each CUDA graph mode (`SceneConfig.warp_graph_mode`).

After each control step, control_part_ms (`part: apply_action`): the control step's own work
(clipping, differential IK, mocap and hand targets) jitted alone, next to the whole step's time.

  python benchmarks/scene_speed.py --batch 16                 # CPU target: batch 16
  python benchmarks/scene_speed.py --batch 1024 4096 8192     # GPU
  python benchmarks/scene_speed.py --batch 4096 --impl warp   # GPU, MuJoCo Warp
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
from _common import emit, peak_memory_gb, timed  # noqa: E402
from mujoco import mjx  # noqa: E402

from tactful_jax import sim  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[16])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default=None, help="append JSON lines to this file")
    ap.add_argument("--iterations", type=int, default=None, help="override SceneConfig.solver_iterations")
    ap.add_argument("--ls-iterations", type=int, default=None)
    ap.add_argument("--max-contact-points", type=int, default=None)
    ap.add_argument("--max-geom-pairs", type=int, default=None)
    ap.add_argument("--max-hull-vertices", type=int, default=None, help="cap object collision hulls (SceneConfig)")
    ap.add_argument("--skip-control", action="store_true", help="time the physics step only")
    ap.add_argument("--stages", action="store_true", help="also time collision, constraints and solver alone")
    ap.add_argument("--impl", choices=("jax", "warp"), default="jax", help="MJX implementation of the physics step")
    ap.add_argument(
        "--warmup",
        type=int,
        default=0,
        help="untimed calls after the first, before timing (Warp's first calls at a batch are slow)",
    )
    ap.add_argument(
        "--warp-graph-mode",
        nargs="+",
        default=[None],
        choices=sim.scene.WARP_GRAPH_MODES,
        help="under Warp: CUDA graph modes to time, each at every batch (SceneConfig.warp_graph_mode)",
    )
    args = ap.parse_args()
    if args.impl == "warp" and args.stages:
        raise SystemExit("--stages times MJX-JAX's stages; not with --impl warp")
    overrides = {
        k: v
        for k, v in dict(
            solver_iterations=args.iterations,
            ls_iterations=args.ls_iterations,
            max_contact_points=args.max_contact_points,
            max_geom_pairs=args.max_geom_pairs,
            max_hull_vertices=args.max_hull_vertices,
        ).items()
        if v is not None
    }
    on_cpu = jax.devices()[0].platform == "cpu"
    flags = os.environ.get("XLA_FLAGS", "")
    if args.impl != "warp" and args.warp_graph_mode != [None]:
        raise SystemExit("--warp-graph-mode needs --impl warp")
    for b, mode in itertools.product(args.batch, args.warp_graph_mode):
        # under Warp the scene's contact buffer is sized for its batch: one scene (and compile) per batch
        warp = dict(impl="warp", warp_scenes=b, warp_graph_mode=mode) if args.impl == "warp" else {}
        scene = sim.make_scene(sim.SceneConfig(**overrides, **warp))
        c = scene.config
        common = dict(objects=list(c.objects), substeps=c.substeps, xla_flags=flags, impl=c.impl,
                      solver_iterations=c.solver_iterations, ls_iterations=c.ls_iterations,
                      max_contact_points=c.max_contact_points, max_geom_pairs=c.max_geom_pairs,
                      max_hull_vertices=c.max_hull_vertices)  # fmt: skip
        if warp:
            common.update(naconmax=b * c.max_contact_points, warp_graph_mode=mode or "default", warmup=args.warmup)
        states = jax.jit(jax.vmap(lambda k, sc=scene: sim.reset(sc, k)))(jax.random.split(jax.random.PRNGKey(0), b))
        physics = jax.jit(jax.vmap(lambda d, sc=scene: mjx.step(sc.mjx_model, d)))
        compile_s, step_s, out = timed(physics, states.data, repeats=args.repeats, warmup=args.warmup)
        assert bool(jnp.isfinite(out.qpos).all()), "non-finite state"
        if on_cpu:
            emit("scene_speed", "cpu_batched_compile_s", round(compile_s, 2), "s", args.out, batch=b, **common)
            emit("scene_speed", "cpu_step_ms", round(step_s * 1e3, 3), "ms", args.out, batch=b, **common)
        emit("scene_speed", "physics_steps_per_s", round(b / step_s), "steps/s", args.out, batch=b,
             method="mjx.step", first_call_s=round(compile_s, 2), **common)  # fmt: skip
        if args.stages:
            stage_ms(scene, states, b, args, common)
        if warp:  # a control step's substeps in one jitted loop (no IK): the loop's buffers stay put
            loop = jax.jit(jax.vmap(lambda d, sc=scene: sim.physics_steps(sc, d)))
            compile_s, loop_s, out = timed(loop, states.data, repeats=args.repeats, warmup=args.warmup)
            assert bool(jnp.isfinite(out.qpos).all()), "non-finite state"
            emit("scene_speed", "physics_steps_per_s", round(b * c.substeps / loop_s), "steps/s", args.out, batch=b,
                 method=f"mjx.step x{c.substeps} fori_loop", first_call_s=round(compile_s, 2), **common)  # fmt: skip
        if not args.skip_control:
            control = jax.jit(jax.vmap(lambda s, a, sc=scene: sim.step(sc, s, a)))
            action = jnp.zeros((b, 12)).at[:, 2].set(-0.3).at[:, 6:].set(0.2)
            _, ctrl_s, out = timed(control, states, action, repeats=max(2, args.repeats // 3), warmup=args.warmup)
            assert bool(jnp.isfinite(out.data.qpos).all()), "non-finite state"
            emit("scene_speed", "control_steps_per_s", round(b / ctrl_s), "steps/s", args.out, batch=b, **common)
            emit("scene_speed", "physics_steps_per_s", round(b * c.substeps / ctrl_s), "steps/s", args.out,
                 batch=b, method="control_step", **common)  # fmt: skip
            # the control step's own part: clipping, differential IK, new mocap and hand targets
            ik = jax.jit(jax.vmap(lambda s, a, sc=scene: sim.apply_action(sc, s, a)))
            _, ik_s, _ = timed(ik, states, action, repeats=args.repeats, warmup=args.warmup)
            emit("scene_speed", "control_part_ms", round(ik_s * 1e3, 3), "ms", args.out, batch=b,
                 part="apply_action", control_ms=round(ctrl_s * 1e3, 3), **common)  # fmt: skip
        if not on_cpu:
            emit("scene_speed", "gpu_memory_gb", round(peak_memory_gb() or float("nan"), 3), "GiB", args.out,
                 batch=b, **common)  # fmt: skip


def stage_ms(scene, states, b, args, common) -> None:
    from mujoco.mjx._src import collision_driver, constraint, solver

    m = scene.mjx_model
    press = jax.jit(jax.vmap(lambda s, a: sim.step(scene, s, a)))
    action = jnp.zeros((b, 12)).at[:, 2].set(-0.5).at[:, 6:].set(0.3)
    for _ in range(20):
        states = press(states, action)
    d = jax.jit(jax.vmap(lambda d: mjx.forward(m, d)))(states.data)
    stages = {
        "collision": lambda d: collision_driver.collision(m, d),
        "make_constraint": lambda d: constraint.make_constraint(m, d),
        "solve": lambda d: solver.solve(m, d),
        "step": lambda d: mjx.step(m, d),
    }
    contacts = float(jnp.mean(jnp.sum(d._impl.contact.dist < 0, axis=-1)))
    for stage, fn in stages.items():
        _, t, _ = timed(jax.jit(jax.vmap(fn)), d, repeats=args.repeats)
        emit("scene_speed", "physics_stage_ms", round(t * 1e3, 3), "ms", args.out, batch=b, stage=stage,
             mean_penetrating_contacts=round(contacts, 2), **common)  # fmt: skip
    # Each collision function group alone (as collision_driver.collision runs it: broad-phase top-k
    # of max_geom_pairs, then the narrow phase).
    max_pairs = int(scene.config.max_geom_pairs)
    for key, pairs in collision_driver._geom_groups(m).items():

        def group(d, key=key):
            contact = collision_driver._contact_groups(m, d)[key]
            geom = contact.geom
            if (
                max_pairs > -1
                and geom.shape[0] > max_pairs
                and not set(key.types) & collision_driver._GEOM_NO_BROADPHASE
            ):
                pos1, pos2 = d.geom_xpos[geom.T]
                size1, size2 = m.geom_rbound[geom.T]
                _, idx = jax.lax.top_k(-(jnp.linalg.norm(pos2 - pos1, axis=-1) - (size1 + size2)), k=max_pairs)
                geom = geom[idx]
            return collision_driver._COLLISION_FUNC[key.types](m, d, key, geom)

        _, t, _ = timed(jax.jit(jax.vmap(group)), d, repeats=args.repeats)
        types = "-".join(mujoco.mjtGeom(int(x)).name.removeprefix("mjGEOM_").lower() for x in key.types)
        emit("scene_speed", "collision_group_ms", round(t * 1e3, 3), "ms", args.out, batch=b, types=types,
             mesh_ids=[int(x) for x in key.data_ids], pairs=len(pairs), narrow_pairs=min(len(pairs), max_pairs)
             if max_pairs > -1 else len(pairs), **common)  # fmt: skip


if __name__ == "__main__":
    main()
