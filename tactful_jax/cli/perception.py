"""`tactful perception-train | perception-eval | perception-export | perception-distill |
perception-export-sampler`: the completion model's jobs."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from tactful_jax.provenance import code_revision


def cmd_train(args) -> int:
    from tactful_jax import checkpoints
    from tactful_jax.perception import PerceptionConfig, init_state, initial_params, make_train_step

    out = Path(args.out)
    config = _resumed_config(args, out, PerceptionConfig)
    # A resumed run's state is its checkpoint's; a fresh one may start from `init_from` weights.
    state = init_state(config, params=None if args.resume else initial_params(config))
    if args.resume:
        step, state = checkpoints.restore_latest(out, state)
        print(f"resumed {out} at step {step}", file=sys.stderr)
    train = make_train_step(config)
    step, logs = _train_loop(args, out, config, state, lambda st, n: train(st, n), {})
    print(json.dumps({"run": str(out), "steps": step, "final_loss": logs.get("loss", float("nan"))}))
    return 0


def _train_loop(args, out: Path, config, state, train, provenance: dict, names: tuple[str, ...] = ("loss",)):
    """Run `train(state, n) -> (state, logs)` to `config.steps` in chunks of `--log-every`: a JSON
    log line per chunk, a checkpoint every `--checkpoint-every` steps, at the end and when
    `--max-minutes` runs out. `logs` holds one value per name in `names`."""
    import jax

    from tactful_jax import checkpoints

    total = config.steps
    chunk = max(1, min(args.log_every, total))
    out.mkdir(parents=True, exist_ok=True)
    log = (out / "metrics.jsonl").open("a")
    t0, start = time.perf_counter(), int(state.step)
    step, last_ckpt, rec = start, start, {}
    made = checkpoints.read_manifest(out)
    commands = [*made.get("commands", []), " ".join(sys.argv)]
    provenance = {**made, **provenance, "commands": commands, "commit": code_revision()}
    while step < total:
        n = min(chunk, total - step)
        state, logs = train(state, n)
        step = int(state.step)
        rate = (step - start) / (time.perf_counter() - t0)
        values = [float(v) for v in jax.numpy.atleast_1d(logs)]
        rec = {"step": step, **dict(zip(names, values, strict=True)), "steps_per_s": round(rate, 3),
               "device": str(jax.devices()[0])}  # fmt: skip
        log.write(json.dumps(rec) + "\n")
        log.flush()
        eta = (total - step) / max(rate, 1e-9)
        print(f"\r[{step}/{total}] loss {values[0]:.4f}  {rate:.2f} it/s  eta {eta:.0f}s", end="", file=sys.stderr)
        out_of_time = args.max_minutes and time.perf_counter() - t0 > 60 * args.max_minutes
        if step - last_ckpt >= args.checkpoint_every or step == total or out_of_time:
            checkpoints.save(out, step, state, config, extra=provenance)
            last_ckpt = step
        if out_of_time:
            print(f"\nstopped at step {step} after --max-minutes {args.max_minutes}; continue with --resume",
                  file=sys.stderr)  # fmt: skip
            break
    print(file=sys.stderr)
    return step, rec


def _resumed_config(args, out: Path, cls):
    """The run's own config (only `steps` may change on --resume) or a fresh one from --config."""
    from tactful_jax import checkpoints
    from tactful_jax.cli.config import load_config
    from tactful_jax.config_utils import build_config

    extra = json.loads(args.set) if args.set else {}
    if args.resume:
        raw = checkpoints.read_config(out)
        if set(extra) - {"steps"}:
            raise ValueError(f"--resume takes only a new 'steps' in --set (the run's config is fixed), got {extra}")
        raw.update(extra)
        return build_config(cls, raw)
    if checkpoints.latest_step(out) is not None:
        raise ValueError(f"{out} already holds checkpoints: pass --resume to continue, or another --out")
    return load_config(args.config, extra, cls=cls)


def cmd_distill(args) -> int:
    import jax

    from tactful_jax import checkpoints
    from tactful_jax.perception import sampler as sm
    from tactful_jax.perception.pretrained import load_run_or_weights, weights_path

    out = Path(args.out)
    config = _resumed_config(args, out, sm.SamplerConfig)
    teacher_path = args.run or (checkpoints.read_manifest(out).get("teacher") if args.resume else None)
    teacher_path = str(teacher_path or weights_path(args.weights))
    pconfig, teacher = load_run_or_weights(teacher_path)
    state = sm.init_state(config, teacher)
    if args.resume:
        step, state = checkpoints.restore_latest(out, state)
        print(f"resumed {out} at step {step} (teacher {teacher_path})", file=sys.stderr)
    t0 = time.perf_counter()
    # The pairs are a pure function of (teacher, config): a resumed run regenerates the same bank.
    pairs = jax.block_until_ready(sm.teacher_pairs(pconfig, teacher, config, jax.random.PRNGKey(config.seed + 7)))
    print(f"{config.pairs} teacher pairs ({config.teacher_steps} DDIM steps) in {time.perf_counter() - t0:.1f}s",
          file=sys.stderr)  # fmt: skip
    train = sm.make_train_step(pconfig, config)
    names = ("loss", "regression", "chamfer")
    step, rec = _train_loop(args, out, config, state, lambda st, n: train(st, teacher, pairs, n),
                            {"teacher": teacher_path}, names)  # fmt: skip
    print(json.dumps({"run": str(out), "steps": step, **{k: rec.get(k) for k in names}}))
    return 0


def cmd_export_sampler(args) -> int:
    from tactful_jax import checkpoints
    from tactful_jax.perception import sampler as sm
    from tactful_jax.perception.pretrained import SAMPLER_DIR, load_weights

    run, dest = Path(args.run), Path(args.out)
    _, teacher = load_weights(dest)  # the sampler belongs to these weights: they must be there
    config, step, state = sm.load_run(run, teacher)
    made = checkpoints.read_manifest(run)
    manifest = {"trained_by": made, "steps": int(step), "exported_by": " ".join(sys.argv), "commit": code_revision()}
    checkpoints.save(dest / SAMPLER_DIR, step, state.ema_params, config, max_to_keep=1, extra=manifest)
    print(json.dumps({"sampler": str(dest / SAMPLER_DIR), "steps": int(step)}))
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
    manifest = {"trained_by": made, "steps": int(step), "exported_by": " ".join(sys.argv), "commit": code_revision()}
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
    d = sub.add_parser("perception-distill", help="distil the many-step DDIM into the fast in-loop sampler")
    d.add_argument("--config", default="sampler_smoke", help="named SamplerConfig in configs/ or a JSON path")
    d.add_argument("--set", default="", help="JSON overrides, e.g. '{\"steps\": 100}'")
    d.add_argument("--run", default="", help="teacher: a training run or weights folder (default: shipped weights)")
    d.add_argument("--weights", default="default", help="teacher: shipped weights when --run is not given")
    d.add_argument("--out", default="runs/sampler", help="run folder (checkpoints, config.json, metrics.jsonl)")
    d.add_argument("--resume", action="store_true", help="continue the run in --out (same teacher)")
    d.add_argument("--log-every", type=int, default=50, help="steps per jitted call and log line")
    d.add_argument("--checkpoint-every", type=int, default=500)
    d.add_argument("--max-minutes", type=float, default=0.0, help="stop (with a checkpoint) after this long")
    cache_arg(d)
    d.set_defaults(fn=cmd_distill)
    xs = sub.add_parser("perception-export-sampler", help="put a distilled sampler into a weights folder")
    xs.add_argument("--run", required=True, help="a perception-distill run")
    xs.add_argument("--out", required=True, help="the teacher's weights folder (the sampler goes in its sampler/)")
    xs.set_defaults(fn=cmd_export_sampler)
