"""`tactful`: one entry point for the project's jobs.

tactful demo            build the bin scene, step a small batch on this machine, print a summary
tactful collect-demos | pretrain-bc | train | eval
                        heuristic demonstrations, behaviour cloning, PPO, per-object evaluation
tactful perception-train | perception-eval | perception-export
                        train, evaluate and ship the shape-completion model
tactful distill | export-student | run
                        a hardware student by DAgger, its NumPy artefact, the 50 Hz loop against
                        the simulated robot
tactful ablate          the paper's Tables I-III (methods, reward pairs, completion): every variant
                        trained and evaluated, Markdown + CSV tables and plots
tactful view | plot-results
                        an episode as a Rerun recording, MP4 and plot; figures from eval outputs
tactful build-assets    regenerate mjcf/ (objects, hand, taxel layout, arm, bin) from the builders
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _configure_jax(cache_dir: str | None) -> None:
    """XLA flags and the compilation cache must be set before JAX starts (see README, CPU speed)."""
    import jax  # XLA reads XLA_FLAGS when the first backend starts, not at import

    # The flag is gone from newer XLA (jax 0.11 rejects it as unknown, and aborts).
    known = tuple(int(x) for x in jax.__version__.split(".")[:2]) < (0, 11)
    if known and CPU_FLAG not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + CPU_FLAG).strip()

    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def cmd_demo(args: argparse.Namespace) -> int:
    _configure_jax(args.cache_dir)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tactful_jax import sim

    config = sim.SceneConfig(objects=tuple(args.objects))
    t0 = time.perf_counter()
    scene = sim.make_scene(config)
    reset = jax.jit(jax.vmap(lambda k: sim.reset(scene, k)))
    step = jax.jit(jax.vmap(lambda s, a: sim.step(scene, s, a)))
    states = reset(jax.random.split(jax.random.PRNGKey(args.seed), args.batch))
    # Scripted motion: descend and close the hand, with a slow wrist turn.
    action = jnp.zeros((args.batch, 12)).at[:, 2].set(-0.5).at[:, 5].set(0.3).at[:, 6:].set(0.3)
    states = step(states, action)
    jax.block_until_ready(states)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.steps - 1):
        states = step(states, action)
    jax.block_until_ready(states)
    run_s = time.perf_counter() - t0
    qpos = np.asarray(states.data.qpos)
    obj = np.asarray(sim.object_positions(scene, states))
    ee = np.asarray(jax.vmap(lambda s: sim.ee_center(scene, s))(states))
    summary = {
        "device": str(jax.devices()[0]),
        "objects": list(config.objects),
        "batch": args.batch,
        "control_steps": args.steps,
        "physics_steps_per_control_step": config.substeps,
        "compile_s": round(compile_s, 2),
        "control_step_ms": round(run_s / max(args.steps - 1, 1) * 1e3, 2),
        "physics_steps_per_s": round(args.batch * config.substeps * (args.steps - 1) / max(run_s, 1e-9)),
        "finite": bool(np.isfinite(qpos).all()),
        "ee_center_z_m": {"min": round(float(ee[:, 2].min()), 4), "max": round(float(ee[:, 2].max()), 4)},
        "objects_inside_bin": bool(
            np.all(obj[..., :2] >= config.bin.lower_m[:2]) and np.all(obj[..., :2] <= config.bin.upper_m[:2])
        ),
        "clipped_actions": int(np.asarray(states.clipped_actions).sum()),
    }
    print(json.dumps(summary, indent=2))
    return 0 if summary["finite"] and summary["objects_inside_bin"] else 1


def cmd_rollout(args: argparse.Namespace) -> int:
    _configure_jax(args.cache_dir)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tactful_jax.cli.config import load_config
    from tactful_jax.envs import BinSearchEnv

    overrides = json.loads(args.set) if args.set else {}
    config = load_config(args.config, overrides)
    env = BinSearchEnv(config)
    out_dir = Path(args.out) if args.out else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(_as_dict(config), indent=2))
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(args.seed), args.batch))
    steps = min(args.steps, config.horizon)
    # Scripted sweep: a slow descent with a sideways sinusoid, fingers opening and closing.
    t0 = time.perf_counter()
    done_at = np.full(args.batch, -1)
    last = None
    for t in range(steps):
        phase = 2 * np.pi * t / 40
        action = jnp.zeros((args.batch, 12)).at[:, 0].set(0.8 * np.sin(phase)).at[:, 1].set(0.8 * np.cos(phase))
        action = action.at[:, 2].set(-0.3).at[:, 6:].set(0.5 * np.sin(2 * phase))
        state = step(state, action)
        done = np.asarray(state.done) > 0
        newly = done & (done_at < 0)
        done_at[newly] = t + 1
        if last is None:
            last = {k: np.asarray(v).copy() for k, v in state.metrics.items()}
        for k, v in state.metrics.items():  # keep each scene's metrics at its episode's end
            keep = done_at < 0
            last[k] = np.where(keep | newly, np.asarray(v), last[k])
        if (done_at > 0).all():
            break
    jax.block_until_ready(state)
    summary = {
        "config": args.config,
        "batch": args.batch,
        "steps_run": t + 1,
        "wall_s": round(time.perf_counter() - t0, 2),
        "episodes_ended": int((done_at > 0).sum()),
        "mean": {k: round(float(np.mean(v)), 5) for k, v in sorted(last.items())},
    }
    print(json.dumps(summary, indent=2))
    if out_dir:
        (out_dir / "rollout.json").write_text(json.dumps(summary, indent=2))
    return 0


def _as_dict(config) -> dict:
    import dataclasses

    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def cmd_build_assets(args: argparse.Namespace) -> int:
    from tactful_jax.cli.build_assets import write_assets

    write_assets(Path(args.out))
    print(f"wrote assets to {args.out}")
    return 0


def _cache_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--cache-dir",
        default=str(Path.home() / ".cache" / "tactful_jax" / "jax"),
        help="JAX persistent compilation cache ('' to disable)",
    )


def build_parser() -> argparse.ArgumentParser:
    from tactful_jax.sim.objects import OBJECT_NAMES, PAPER_OBJECTS

    p = argparse.ArgumentParser(
        prog="tactful", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="build the scene, step a small batch, print a summary (the small default job)")
    d.add_argument("--batch", type=int, default=16, help="parallel scenes (default 16)")
    d.add_argument("--steps", type=int, default=20, help="control steps at 20 Hz (default 20)")
    d.add_argument(
        "--objects",
        nargs="+",
        default=list(PAPER_OBJECTS),
        metavar="NAME",
        help=f"library objects in the bin (default: the paper's three); any of {', '.join(OBJECT_NAMES)}",
    )
    d.add_argument("--seed", type=int, default=0)
    d.add_argument(
        "--cache-dir",
        default=str(Path.home() / ".cache" / "tactful_jax" / "jax"),
        help="JAX persistent compilation cache ('' to disable)",
    )
    d.set_defaults(fn=cmd_demo)
    r = sub.add_parser("rollout", help="run the task with a scripted sweep and print per-episode metrics")
    r.add_argument("--config", default="smoke", help="named config in configs/ (smoke, paper) or a JSON path")
    r.add_argument("--set", default="", help='JSON overrides, e.g. \'{"horizon": 20, "target": "cube"}\'')
    r.add_argument("--batch", type=int, default=4)
    r.add_argument("--steps", type=int, default=40, help="control steps at most (default 40)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", default="", help="folder for the resolved config and the summary")
    r.add_argument("--cache-dir", default=str(Path.home() / ".cache" / "tactful_jax" / "jax"))
    r.set_defaults(fn=cmd_rollout)
    from tactful_jax.cli import ablate, deploy, learn, perception, view

    perception.add_parsers(sub, _cache_arg)
    learn.add_parsers(sub, _cache_arg)
    deploy.add_parsers(sub, _cache_arg)
    view.add_parsers(sub, _cache_arg)
    ablate.add_parsers(sub, _cache_arg)
    b = sub.add_parser("build-assets", help="regenerate mjcf/ from the Python builders")
    b.add_argument("--out", default="mjcf", help="output folder (default: ./mjcf)")
    b.set_defaults(fn=cmd_build_assets)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command in ("demo", "rollout") and (args.batch < 1 or args.steps < 2):
        print("tactful: --batch must be >= 1 and --steps >= 2", file=sys.stderr)
        return 2
    if hasattr(args, "cache_dir"):
        _configure_jax(args.cache_dir)
    try:
        return args.fn(args)
    except ValueError as e:  # bad input (unknown object, bin too small, ...): a clear message, no trace
        print(f"tactful: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
