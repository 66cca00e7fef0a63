"""Where a batched step's device time goes, from one compile: the step runs a few times under the JAX
profiler, its kernels' times (the Perfetto trace's events for the compiled module's HLO ops) are
summed per call and attributed to the source of each op (the op's metadata in the compiled HLO: the
file and function scope it was traced from). A fused kernel is attributed to its root op's source.

Targets: physics (one mjx.step), control (sim.step: IK + substeps), task (env.step of --config).
Metrics: step_device_ms (all kernels of the module, per call), device_ms_by_source (`source`: the
file, e.g. collision_convex.py, solver.py, taxels.py; `scope`: MJX's named stage for MJX files,
fwd_position/solve/...), op_device_ms (the `--top` costliest ops with their source line).

  python benchmarks/step_profile.py --target physics --batch 4                 # CPU
  python benchmarks/step_profile.py --target task --config paper --batch 4096  # GPU
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _common import emit  # noqa: E402

MJX_SCOPES = ("fwd_position", "fwd_velocity", "fwd_actuation", "fwd_acceleration", "solve", "euler", "implicit",
              "rungekutta4")  # fmt: skip
_INSTR = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?\s([a-z][\w\-]*)\(.*?metadata=\{([^}]*)\}")
_FIELD = re.compile(r'(op_name|source_file|source_line|stack_frame_id)=(?:"([^"]*)"|(\d+))')
_CONTAINERS = {"while", "conditional", "call"}  # their events span their bodies' ops (CPU)


def _frames(hlo_text: str) -> dict[int, tuple[str, str, int]]:
    """{stack frame id: (file, function, line)} from the module's FileNames ... StackFrames tables."""
    tables, name = collections.defaultdict(dict), None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            name = line
            continue
        if name is None or not line.strip():
            name = None if not line.strip() else name
            continue
        key, _, rest = line.strip().partition(" ")
        if rest.startswith('"'):
            tables[name][int(key)] = rest.strip('"')
        else:
            tables[name][int(key)] = dict((k, int(v)) for k, v in re.findall(r"(\w+)=(-?\d+)", rest))
    out = {}
    for sid, frame in tables["StackFrames"].items():
        loc = tables["FileLocations"].get(frame.get("file_location_id"), {})
        out[sid] = (tables["FileNames"].get(loc.get("file_name_id"), ""),
                    tables["FunctionNames"].get(loc.get("function_name_id"), ""), loc.get("line", 0))  # fmt: skip
    return out


def op_sources(hlo_text: str) -> dict[str, tuple[str, str, str, int]]:
    """{instruction name: (op_name, source file, function, line)} from compiled HLO text (metadata
    with source_file/source_line, or with stack_frame_id into the module's frame tables); container
    ops (while, conditional, call) are left out."""
    frames, out = _frames(hlo_text), {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m or m.group(2) in _CONTAINERS:
            continue
        f = {k: s or n for k, s, n in _FIELD.findall(m.group(3))}
        src, fn, ln = frames.get(int(f.get("stack_frame_id", -1)), (f.get("source_file", ""), "", 0))
        out[m.group(1)] = (f.get("op_name", ""), src, fn, int(f.get("source_line", ln) or 0))
    return out


def kernel_times(trace_dir: str, module: str) -> dict[str, float]:
    """{hlo op: summed duration in microseconds} of the module's events in the Perfetto trace; on a
    GPU only the device's tracks (the kernels), not the host's launch events."""
    (path,) = glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    with gzip.open(path) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events if e.get("ph") == "M"
             and e.get("name") == "process_name"}  # fmt: skip
    device = {pid for pid, n in names.items() if "/device:" in n and "CPU" not in n.upper()}
    times = collections.Counter()
    for e in events:
        args = e.get("args") or {}
        if e.get("ph") != "X" or args.get("hlo_module") != module or "hlo_op" not in args:
            continue
        if device and e["pid"] not in device:
            continue
        times[args["hlo_op"]] += float(e.get("dur", 0.0))
    if not times:  # say what the trace holds, to adapt the filter to another profiler's naming
        sample = [e.get("args") for e in events if e.get("ph") == "X" and (not device or e["pid"] in device)][:5]
        print(f"processes {sorted(set(names.values()))}; events {sample}", file=sys.stderr)
    return times


def scope_of(op_name: str, source_file: str) -> str:
    base = os.path.basename(source_file)
    if "mjx" in source_file:
        parts = op_name.split("/")
        for s in MJX_SCOPES:
            if s in parts:
                return s
        return "mjx (other)"
    return base or "(no source)"


def profile(compiled, args: tuple, calls: int = 3) -> tuple[dict[str, float], dict[str, tuple[str, str, str, int]]]:
    """({leaf HLO op: device milliseconds per call}, `op_sources` of the module) of a compiled
    function (`jax.jit(f).lower(...).compile()`) run `calls` times on `args` under the profiler."""
    text = compiled.as_text()
    module = re.search(r"HloModule ([\w.\-]+)", text).group(1)
    sources = op_sources(text)
    jax.block_until_ready(compiled(*args))  # warm
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        for _ in range(calls):
            jax.block_until_ready(compiled(*args))
        jax.profiler.stop_trace()
        times = kernel_times(tmp, module)
    if not times:
        raise RuntimeError(f"no events of module {module} in the profiler's trace")
    return {op: us / calls / 1e3 for op, us in times.items() if op in sources}, sources


def build(args):
    from tactful_jax import sim

    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    action = jnp.zeros((args.batch, 12)).at[:, 2].set(-0.5).at[:, 6:].set(0.3)
    if args.target == "task":
        from task_speed import fill_buffer

        from tactful_jax.cli.config import load_config
        from tactful_jax.envs import BinSearchEnv

        env = BinSearchEnv(load_config(args.config, json.loads(args.set)))
        state = jax.jit(jax.vmap(env.reset))(keys)
        state = jax.jit(jax.vmap(lambda s, k: fill_buffer(env, s, k, args.fill)))(state, keys)
        extra = dict(config=args.config, overrides=json.loads(args.set), fill=args.fill)
        return jax.jit(jax.vmap(env.step)), (state, action), extra
    scene = sim.make_scene(sim.SceneConfig(**json.loads(args.scene)))
    states = jax.jit(jax.vmap(lambda k: sim.reset(scene, k)))(keys)
    press = jax.jit(jax.vmap(lambda s, a: sim.step(scene, s, a)))
    for _ in range(args.settle):  # in contact, as during exploration
        states = press(states, action)
    if args.target == "control":
        return press, (states, action), dict(scene=json.loads(args.scene))
    from mujoco import mjx

    return jax.jit(jax.vmap(lambda d: mjx.step(scene.mjx_model, d))), (states.data,), dict(scene=json.loads(args.scene))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--target", choices=("physics", "control", "task"), default="physics")
    ap.add_argument("--config", default="smoke", help="task config (--target task)")
    ap.add_argument("--set", default="{}", help="JSON overrides of the task config")
    ap.add_argument("--fill", type=int, default=512, help="points in each buffer (task; as task_speed.py)")
    ap.add_argument("--scene", default="{}", help="JSON SceneConfig overrides (physics, control)")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--settle", type=int, default=20, help="control steps pressing down before profiling physics")
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    fn, fn_args, extra = build(args)
    t0 = time.perf_counter()
    compiled = fn.lower(*fn_args).compile()
    compile_s = time.perf_counter() - t0
    per_call, sources = profile(compiled, fn_args, args.calls)
    total = sum(per_call.values())
    fields = dict(batch=args.batch, target=args.target, compile_s=round(compile_s, 2), **extra)
    emit("step_profile", "step_device_ms", round(total, 3), "ms", args.out, ops=len(per_call), **fields)
    by = collections.defaultdict(float)
    for op, ms in per_call.items():
        op_name, src, _, _ = sources[op]
        by[(scope_of(op_name, src), os.path.basename(src) or "(no source)")] += ms
    for (scope, src), ms in sorted(by.items(), key=lambda kv: -kv[1]):
        emit("step_profile", "device_ms_by_source", round(ms, 3), "ms", args.out, scope=scope, source=src,
             fraction=round(ms / total, 4), **fields)  # fmt: skip
    for op, ms in sorted(per_call.items(), key=lambda kv: -kv[1])[: args.top]:
        op_name, src, fn, line = sources[op]
        where = f"{os.path.basename(src)}:{line}"
        emit("step_profile", "op_device_ms", round(ms, 3), "ms", args.out, op=op, source=where, function=fn,
             op_name=op_name[-160:], fraction=round(ms / total, 4), **fields)  # fmt: skip


if __name__ == "__main__":
    main()
