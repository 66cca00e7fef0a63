"""`tactful perception-train | perception-eval | perception-export`: the completion model's jobs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _commit() -> str:
    if os.environ.get("TACTFUL_COMMIT"):
        return os.environ["TACTFUL_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent)  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cmd_train(args) -> int:
    import jax

    from tactful_jax import checkpoints
    from tactful_jax.cli.config import load_config
    from tactful_jax.perception import PerceptionConfig, init_state, make_train_step

    out = Path(args.out)
    if args.resume:
        from tactful_jax.config_utils import build_config

        raw = checkpoints.read_config(out)
        extra = json.loads(args.set) if args.set else {}
        if set(extra) - {"steps"}:
            raise ValueError(f"--resume takes only a new 'steps' in --set (the run's config is fixed), got {extra}")
        raw.update(extra)
        config = build_config(PerceptionConfig, raw)
        step, state = checkpoints.restore_latest(out, init_state(config))
        print(f"resumed {out} at step {step}", file=sys.stderr)
    else:
        if checkpoints.latest_step(out) is not None:
            raise ValueError(f"{out} already holds checkpoints: pass --resume to continue, or another --out")
        overrides = json.loads(args.set) if args.set else {}
        config = load_config(args.config, overrides, cls=PerceptionConfig)
        state = init_state(config)
    total = config.steps
    chunk = max(1, min(args.log_every, total))
    train = make_train_step(config)
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "metrics.jsonl").open("a")
    t0, start = time.perf_counter(), int(state.step)
    step = start
    last_ckpt = start
    loss = float("nan")
    made = checkpoints.read_manifest(out)
    provenance = {"commands": [*made.get("commands", []), " ".join(sys.argv)], "commit": _commit()}
    while step < total:
        n = min(chunk, total - step)
        state, loss = train(state, n)
        step = int(state.step)
        rate = (step - start) / (time.perf_counter() - t0)
        rec = {"step": step, "loss": float(loss), "steps_per_s": round(rate, 3), "device": str(jax.devices()[0])}
        log.write(json.dumps(rec) + "\n")
        log.flush()
        eta = (total - step) / max(rate, 1e-9)
        print(f"\r[{step}/{total}] loss {float(loss):.4f}  {rate:.2f} it/s  eta {eta:.0f}s", end="", file=sys.stderr)
        out_of_time = args.max_minutes and time.perf_counter() - t0 > 60 * args.max_minutes
        if step - last_ckpt >= args.checkpoint_every or step == total or out_of_time:
            checkpoints.save(out, step, state, config, extra=provenance)
            last_ckpt = step
        if out_of_time:
            print(f"\nstopped at step {step} after --max-minutes {args.max_minutes}; continue with --resume",
                  file=sys.stderr)  # fmt: skip
            break
    print(file=sys.stderr)
    print(json.dumps({"run": str(out), "steps": step, "final_loss": float(loss)}))
    return 0


def _load_params(args):
    from tactful_jax.perception.pretrained import load_pretrained, load_run_or_weights

    return load_run_or_weights(args.run) if args.run else load_pretrained(args.weights)


def cmd_eval(args) -> int:
    import jax

    from tactful_jax.perception import evaluate

    config, params = _load_params(args)
    objects = tuple(args.objects) if args.objects else None
    res = evaluate(config, params, jax.random.PRNGKey(args.seed), objects, args.views, args.sampler_steps)
    print(json.dumps(res, indent=2))
    return 0


def cmd_export(args) -> int:
    from tactful_jax import checkpoints
    from tactful_jax.config_utils import build_config
    from tactful_jax.perception import PerceptionConfig, init_state

    run = Path(args.run)
    config = build_config(PerceptionConfig, checkpoints.read_config(run))
    step, state = checkpoints.restore_latest(run, init_state(config))
    made = checkpoints.read_manifest(run)
    manifest = {"trained_by": made, "steps": int(step), "exported_by": " ".join(sys.argv), "commit": _commit()}
    checkpoints.save(Path(args.out), step, state.ema_params, config, max_to_keep=1, extra=manifest)
    print(json.dumps({"weights": args.out, "steps": int(step)}))
    return 0


def add_parsers(sub, cache_arg) -> None:
    t = sub.add_parser("perception-train", help="train the completion model (encoder + diffusion) on partial views")
    t.add_argument("--config", default="perception_smoke", help="named config in configs/ or a JSON path")
    t.add_argument("--set", default="", help="JSON overrides, e.g. '{\"steps\": 100}'")
    t.add_argument("--out", default="runs/perception", help="run folder (checkpoints, config.json, metrics.jsonl)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    t.add_argument("--log-every", type=int, default=50, help="steps per jitted call and log line")
    t.add_argument("--checkpoint-every", type=int, default=500)
    t.add_argument(
        "--max-minutes",
        type=float,
        default=0.0,
        help="stop (with a checkpoint) after this long; 0 = no limit. Resume with --resume",
    )
    cache_arg(t)
    t.set_defaults(fn=cmd_train)
    e = sub.add_parser("perception-eval", help="completion vs raw Chamfer on fresh partial views, per object")
    e.add_argument("--run", default="", help="a training run or exported weights folder (default: shipped weights)")
    e.add_argument("--weights", default="default", help="name of shipped weights when --run is not given")
    e.add_argument("--objects", nargs="*", default=None, help="objects to evaluate (default: the config's)")
    e.add_argument("--views", type=int, default=64, help="views per object")
    e.add_argument("--sampler-steps", type=int, default=None, help="DDIM steps (default: the evaluation sampler's)")
    e.add_argument("--seed", type=int, default=1)
    cache_arg(e)
    e.set_defaults(fn=cmd_eval)
    x = sub.add_parser("perception-export", help="write a run's EMA weights as a shippable weights folder")
    x.add_argument("--run", required=True)
    x.add_argument("--out", required=True)
    x.set_defaults(fn=cmd_export)
