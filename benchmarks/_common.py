"""Shared helpers for benchmark scripts: JSON lines with the fields every result carries."""

from __future__ import annotations

import json
import os
import time

import jax

from tactful_jax.provenance import code_revision, device_name

_REVISION = code_revision(os.path.dirname(os.path.abspath(__file__)))
"""Read when the script starts: a commit made while a long benchmark runs is not the code it ran."""


def commit() -> str:
    """The measured code's git revision ("+dirty" when tracked files differ; TACTFUL_COMMIT overrides),
    as it was when the benchmark started."""
    return _REVISION


def emit(benchmark: str, metric: str, value: float, unit: str, out=None, **fields) -> dict:
    row = {"benchmark": benchmark, "metric": metric, "value": value, "unit": unit, "device": device_name(),
           "commit": commit(), "jax": jax.__version__, **fields}  # fmt: skip
    line = json.dumps(row)
    print(line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")
    return row


def timed(fn, *args, repeats: int = 10, warmup: int = 0):
    """(compile+first-call seconds, median seconds per call after it and `warmup` untimed calls, last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    for _ in range(warmup):
        out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    times.sort()
    return first, times[len(times) // 2], out


def peak_memory_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def synthetic_demos(config: str, samples: int, episode_steps: int = 2000, seed: int = 0, saturate: float = 0.0,
                    overrides: str = ""):  # fmt: skip
    """(experiment (`config` with the JSON `overrides`, as `--set`), the paper task's policy networks under its
    ppo.policy, `Demos` of standard-normal
    observations in its layout, k = 10). Expert actions uniform in [-1, 1], or with `saturate` > 0
    clip(N(0, saturate), -1, 1) (the heuristic's clipped commands: many exactly at the bounds)."""
    import argparse

    import numpy as np

    from tactful_jax.agents.rollout import Demos
    from tactful_jax.cli import learn
    from tactful_jax.envs.bin_search import OBS_SIZE
    from tactful_jax.networks import make_policy_networks

    exp = learn._experiment(argparse.Namespace(config=config, set=overrides))
    k, n_extra, n_actions = 10, 7, 12
    rng = np.random.default_rng(seed)
    episode = np.arange(samples) // episode_steps
    if saturate > 0:
        action = np.clip(rng.normal(0, saturate, (samples, n_actions)), -1, 1)
    else:
        action = rng.uniform(-1, 1, (samples, n_actions))
    demos = Demos(rng.normal(size=(samples, OBS_SIZE)).astype(np.float32),
                  rng.normal(size=(samples, n_extra)).astype(np.float32), action.astype(np.float32), episode,
                  np.arange(samples) % episode_steps, k)  # fmt: skip
    return exp, make_policy_networks(exp.ppo.policy, k, OBS_SIZE, n_actions, n_extra), demos
