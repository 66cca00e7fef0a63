"""Peak memory and time of `pretrain-bc`'s fit (`agents.bc.train_bc`, the paper's networks) on
synthetic demonstrations, fed as `Demos` (windows rebuilt a minibatch at a time on the device) or
as the materialised k-windows (what BC did before): each in its own process, so that the peak
resident memory (`ru_maxrss`) is the fit's alone.

Metrics: bc_peak_rss_gb (host), bc_peak_device_gb (where JAX reports it: GPUs), bc_fit_s (the whole
fit, compiles included), with `method` rows | windows and `batch` the samples.

  python benchmarks/bc_memory.py --samples 10000 --out benchmarks/results/bc_memory.jsonl      # CPU
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))

from _common import emit, peak_memory_gb, synthetic_demos  # noqa: E402


def fit(source: str, samples: int, episode_steps: int, epochs: int, config: str) -> dict:
    import jax.numpy as jnp

    from tactful_jax.agents.bc import BCConfig, train_bc

    exp, nets, demos = synthetic_demos(config, samples, episode_steps)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    t0 = time.perf_counter()
    obs = demos if source == "rows" else jnp.asarray(demos.windows())
    res = train_bc(nets, obs, jnp.asarray(demos.action), BCConfig(policy=exp.ppo.policy, epochs=epochs))
    float(res.val_loss[-1])
    return {"fit_s": time.perf_counter() - t0, "rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            "rss_before_gb": before, "device_gb": peak_memory_gb(), "val_loss": float(res.val_loss[-1]),
            "window_gb": samples * demos.window_size * 4 / 2**30}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--episode-steps", type=int, default=2000)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--config", default="experiment_paper", help="whose networks (ppo.policy)")
    ap.add_argument("--methods", nargs="+", default=["rows", "windows"], choices=["rows", "windows"])
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(fit(args.child, args.samples, args.episode_steps, args.epochs, args.config)))
        return
    for method in args.methods:
        cmd = [sys.executable, __file__, "--child", method, "--samples", str(args.samples), "--episode-steps",
               str(args.episode_steps), "--epochs", str(args.epochs), "--config", args.config]  # fmt: skip
        got = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
        fields = dict(method=method, batch=args.samples, epochs=args.epochs, config=args.config,
                      window_gb=got["window_gb"], rss_before_gb=got["rss_before_gb"],
                      val_loss=got["val_loss"])  # fmt: skip
        emit("bc_memory", "bc_peak_rss_gb", got["rss_gb"], "GiB", args.out, **fields)
        if got["device_gb"] is not None:
            emit("bc_memory", "bc_peak_device_gb", got["device_gb"], "GiB", args.out, **fields)
        emit("bc_memory", "bc_fit_s", got["fit_s"], "s", args.out, **fields)


if __name__ == "__main__":
    main()
