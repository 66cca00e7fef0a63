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
