"""Shape completion and identification quality, and completion speed (run on the GPU).

Metrics (one JSON line each):
  completion_chamfer_m, raw_chamfer_m   per object, `method` loop_<k> / eval_<k> (teacher DDIM
                                        steps) or distilled_<k>[_bf16] (the distilled in-loop
                                        sampler, float32 / bfloat16 denoiser), on fresh partial
                                        views (20-50 % coverage) never trained on;
  identification_accuracy               per object at 30 % coverage, `method` completed (symmetric
                                        ICP on the completion) or raw (one-way ICP on the partial
                                        cloud), `library` paper (3 objects) or all (8);
  completion_ms                         completing `--batch` clouds, per sampler (distilled: also
                                        at 512 points).

  python benchmarks/perception_quality.py --run runs/perception --batch 4096 --out results.jsonl
  python benchmarks/perception_quality.py --weights default --views 8 --batch 64       # CPU, small
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, timed  # noqa: E402

from tactful_jax.perception import (  # noqa: E402
    IdentifyConfig,
    complete,
    evaluate,
    identify,
    make_library,
    make_object_bank,
    sample_view,
)
from tactful_jax.perception.pretrained import load_run_or_weights, load_sampler, weights_path  # noqa: E402
from tactful_jax.sim.objects import HELD_OUT_OBJECTS, OBJECT_NAMES, PAPER_OBJECTS  # noqa: E402

GROUPS = {"paper": PAPER_OBJECTS, "held_out": HELD_OUT_OBJECTS}
"""Completion quality's object groups."""
LIBRARIES = {"paper": PAPER_OBJECTS, "all": OBJECT_NAMES}
"""Identification's libraries: the paper's 3 objects, all 8."""


def load(args):
    """(config, teacher params, sampler or None): a run/weights folder or shipped weights; the
    distilled sampler from `--sampler-run` (a perception-distill run) or the weights' sampler/."""
    from tactful_jax.perception import sampler as sm

    path = args.run or str(weights_path(args.weights))
    config, params = load_run_or_weights(path)
    if args.sampler_run:
        scfg, _, state = sm.load_run(args.sampler_run, params)
        return config, params, (scfg, state.ema_params)
    return config, params, load_sampler(path, params)


def samplers(config, params, sampler):
    """[(method, perception config, params, steps)]: the teacher's DDIM in-loop and evaluation
    samplers, and the distilled sampler in float32 and bfloat16 when there is one."""
    out = [(f"loop_{config.loop_sampler_steps}", config, params, config.loop_sampler_steps),
           (f"eval_{config.eval_sampler_steps}", config, params, config.eval_sampler_steps)]  # fmt: skip
    if sampler is not None:
        from tactful_jax.perception.sampler import merge

        scfg, student = sampler
        for dtype in ("float32", "bfloat16"):
            net = dataclasses.replace(config.network, denoiser_dtype=dtype)
            name = f"distilled_{scfg.student_steps}" + ("_bf16" if dtype == "bfloat16" else "")
            out.append((name, dataclasses.replace(config, network=net), merge(params, student), scfg.student_steps))
    return out


def identification(config, params, names, library_names, views, steps, key):
    chunk = min(64, views)
    lib = make_library(library_names, 256)
    icfg_c, icfg_r = IdentifyConfig(model_points=256), IdentifyConfig(model_points=256, mode="one_way")
    vcfg = dataclasses.replace(config.views, coverage=(0.3, 0.3))
    bank = make_object_bank(names, vcfg.spacing_m)

    @jax.jit
    def run(key, obj):
        k_v, k_s = jax.random.split(key)
        v = jax.vmap(lambda k: sample_view(k, bank, vcfg, obj))(jax.random.split(k_v, chunk))
        done = complete(config.network, params, k_s, v.points, v.mask, config.completion_points, steps)
        full = jnp.ones(done.shape[:2], bool)
        best_c = jax.vmap(lambda c, m: identify(lib, c, m, icfg_c).best)(done, full)
        best_r = jax.vmap(lambda c, m: identify(lib, c, m, icfg_r).best)(v.points, v.mask)
        return best_c, best_r

    out = {}
    for i, name in enumerate(names):
        truth = library_names.index(name)
        bc, br = [], []
        for j in range((views + chunk - 1) // chunk):
            c, r = run(jax.random.fold_in(key, 100 * i + j), jnp.int32(i))
            bc.append(np.asarray(c))
            br.append(np.asarray(r))
        bc, br = np.concatenate(bc)[:views], np.concatenate(br)[:views]
        out[name] = {"completed": float(np.mean(bc == truth)), "raw": float(np.mean(br == truth))}
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--run", default="", help="training run or exported weights (default: shipped weights)")
    p.add_argument("--weights", default="default")
    p.add_argument("--sampler-run", default="", help="a perception-distill run (default: the weights' sampler/)")
    p.add_argument("--views", type=int, default=256, help="views per object")
    p.add_argument("--batch", type=int, default=4096, help="clouds completed at once for completion_ms")
    p.add_argument("--skip", nargs="*", default=[], choices=["quality", "identification", "speed"])
    p.add_argument("--methods", nargs="*", default=None, help="only these samplers (e.g. distilled_1 eval_64)")
    p.add_argument(
        "--coverage",
        nargs=2,
        type=float,
        default=None,
        metavar=("LOW", "HIGH"),
        help="quality views' surface coverage, drawn uniformly (default 0.2-0.5, whatever the training range)",
    )
    p.add_argument("--libraries", nargs="*", default=list(LIBRARIES), choices=list(LIBRARIES))
    p.add_argument("--groups", nargs="*", default=list(GROUPS), choices=list(GROUPS))
    p.add_argument("--out", default=None)
    args = p.parse_args()
    config, params, sampler = load(args)
    weights = args.run or f"pretrained:{args.weights}"
    common = {"weights": weights, "out": args.out}
    if args.sampler_run:
        common["sampler"] = args.sampler_run
    every = samplers(config, params, sampler)
    unknown = sorted(set(args.methods or ()) - {s[0] for s in every})
    if unknown:
        p.error(f"--methods: no sampler named {unknown} for these weights (they have {[s[0] for s in every]})")
    todo = [s for s in every if args.methods is None or s[0] in args.methods]
    key = jax.random.PRNGKey(20261214)  # never the training stream (seeded by config.seed)
    if "quality" not in args.skip:
        for i, (method, cfg, prm, steps) in enumerate(todo):
            cov = tuple(args.coverage) if args.coverage else (0.2, 0.5)  # the goal regime
            coverage = "-".join(f"{c:g}" for c in cov)
            for group in args.groups:
                res = evaluate(
                    cfg, prm, key, GROUPS[group], args.views, steps, chunk=min(256, args.views), coverage=cov
                )
                for name, r in res.items():
                    f = {"object": name, "group": group, "views": args.views, "coverage": coverage}
                    emit("perception_quality", "completion_chamfer_m", r["completion_chamfer_m"], "m",
                         method=method, std=r["completion_std_m"], **f, **common)  # fmt: skip
                    if i == 0:
                        emit("perception_quality", "raw_chamfer_m", r["raw_chamfer_m"], "m", method="raw",
                             std=r["raw_std_m"], **f, **common)  # fmt: skip
    if "identification" not in args.skip:
        for method, cfg, prm, steps in todo:
            if method.startswith("loop_"):
                continue
            for library in args.libraries:
                names = LIBRARIES[library]
                res = identification(cfg, prm, names, names, args.views, steps, jax.random.fold_in(key, 7))
                for name, r in res.items():
                    for kind, acc in r.items():
                        emit("perception_quality", "identification_accuracy", acc, "fraction", object=name,
                             method=method if kind == "completed" else "raw", library=library, coverage=0.3,
                             views=args.views, **common)  # fmt: skip
    if "speed" not in args.skip:
        bank = make_object_bank(PAPER_OBJECTS, config.views.spacing_m)
        views = jax.jit(jax.vmap(lambda k: sample_view(k, bank, config.views)))(
            jax.random.split(key, args.batch))  # fmt: skip
        for method, cfg, prm, steps in todo:
            sizes = sorted({cfg.completion_points, 512} if method.startswith("distilled") else {cfg.completion_points})
            for points in sizes:
                fn = jax.jit(lambda pts, m, c=cfg, w=prm, s=steps, n=points: complete(c.network, w, key, pts, m, n, s))
                first, t, _ = timed(fn, views.points, views.mask, repeats=5)
                emit("perception_speed", "completion_ms", t * 1e3, "ms", batch=args.batch, method=method,
                     points=points, compile_s=round(first, 2), **common)  # fmt: skip


if __name__ == "__main__":
    main()
