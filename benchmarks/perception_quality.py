"""Shape completion and identification quality, and completion speed (run on the GPU).

Metrics (one JSON line each):
  completion_chamfer_m, raw_chamfer_m   per object, `method` loop_<k> / eval_<k> (DDIM steps), on
                                        fresh partial views (20-50 % coverage) never trained on;
  identification_accuracy               per object at 30 % coverage, `method` completed (symmetric
                                        ICP on the completion) or raw (one-way ICP on the partial
                                        cloud), `library` paper (3 objects) or all (8);
  completion_ms                         completing `--batch` clouds, per sampler.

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
from tactful_jax.perception.pretrained import load_pretrained, load_run_or_weights  # noqa: E402
from tactful_jax.sim.objects import HELD_OUT_OBJECTS, OBJECT_NAMES, PAPER_OBJECTS  # noqa: E402


def load(args):
    return load_run_or_weights(args.run) if args.run else load_pretrained(args.weights)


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
    p.add_argument("--views", type=int, default=256, help="views per object")
    p.add_argument("--batch", type=int, default=4096, help="clouds completed at once for completion_ms")
    p.add_argument("--skip", nargs="*", default=[], choices=["quality", "identification", "speed"])
    p.add_argument("--out", default=None)
    args = p.parse_args()
    config, params = load(args)
    weights = args.run or f"pretrained:{args.weights}"
    common = {"weights": weights, "out": args.out}
    loop, ev = config.loop_sampler_steps, config.eval_sampler_steps
    key = jax.random.PRNGKey(20261214)  # never the training stream (seeded by config.seed)
    if "quality" not in args.skip:
        for steps in (loop, ev):
            for group, names in (("paper", PAPER_OBJECTS), ("held_out", HELD_OUT_OBJECTS)):
                res = evaluate(config, params, key, names, args.views, steps, chunk=min(256, args.views))
                for name, r in res.items():
                    f = {"object": name, "group": group, "views": args.views, "coverage": "0.2-0.5"}
                    emit("perception_quality", "completion_chamfer_m", r["completion_chamfer_m"], "m",
                         method=f"{'loop' if steps == loop else 'eval'}_{steps}", std=r["completion_std_m"], **f,
                         **common)  # fmt: skip
                    if steps == loop:
                        emit("perception_quality", "raw_chamfer_m", r["raw_chamfer_m"], "m", method="raw",
                             std=r["raw_std_m"], **f, **common)  # fmt: skip
    if "identification" not in args.skip:
        for library, names, lib_names in (("paper", PAPER_OBJECTS, PAPER_OBJECTS), ("all", OBJECT_NAMES, OBJECT_NAMES)):
            res = identification(config, params, names, lib_names, args.views, ev, jax.random.fold_in(key, 7))
            for name, r in res.items():
                for method, acc in r.items():
                    emit("perception_quality", "identification_accuracy", acc, "fraction", object=name,
                         method=method, library=library, coverage=0.3, views=args.views, **common)  # fmt: skip
    if "speed" not in args.skip:
        bank = make_object_bank(PAPER_OBJECTS, config.views.spacing_m)
        views = jax.jit(jax.vmap(lambda k: sample_view(k, bank, config.views)))(
            jax.random.split(key, args.batch))  # fmt: skip
        for name, steps in (("loop", loop), ("eval", ev)):
            fn = jax.jit(lambda pts, m, s=steps: complete(config.network, params, key, pts, m,
                                                          config.completion_points, s))  # fmt: skip
            first, t, _ = timed(fn, views.points, views.mask, repeats=5)
            emit("perception_speed", "completion_ms", t * 1e3, "ms", batch=args.batch, method=f"{name}_{steps}",
                 points=config.completion_points, compile_s=round(first, 2), **common)  # fmt: skip


if __name__ == "__main__":
    main()
