"""benchmarks/step_profile.py: device time attributed to the source lines that traced each op."""

import inspect
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import step_profile  # noqa: E402


def heavy(x):
    for _ in range(4):
        x = jnp.tanh(x @ x)  # HEAVY
    return x


def light(x):
    return x + 1.0  # LIGHT


def _line(fn, tag):
    src, start = inspect.getsourcelines(fn)
    return start + next(i for i, s in enumerate(src) if tag in s)


def test_time_goes_to_the_matmul_line():
    x = jnp.ones((384, 384)) / 384
    compiled = jax.jit(lambda x: light(heavy(x))).lower(x).compile()
    per_call, sources = step_profile.profile(compiled, (x,), calls=2)
    assert per_call and all(ms >= 0 for ms in per_call.values())
    top = max(per_call, key=per_call.get)
    _, src, fn, line = sources[top]
    assert (os.path.basename(src), fn, line) == ("test_step_profile.py", "heavy", _line(heavy, "HEAVY"))
    # The loop's four matmuls are leaves of the unrolled/while body, counted once each call: their
    # time dominates the elementwise `light`.
    heavy_ms = sum(ms for op, ms in per_call.items() if sources[op][2] == "heavy")
    light_ms = sum(ms for op, ms in per_call.items() if sources[op][2] == "light")
    assert heavy_ms > 5 * light_ms


def test_frame_tables_parse():
    text = """HloModule m

FileNames
1 "/a/collision_convex.py"

FunctionNames
1 "_sat_gaussmap"

FileLocations
1 {file_name_id=1 function_name_id=1 line=836 end_line=836 column=4 end_column=24}

StackFrames
1 {file_location_id=1 parent_frame_id=1}

ENTRY %main (p: f32[8]) -> f32[8] {
  %p = f32[8]{0} parameter(0), metadata={op_name="p"}
  %w = (f32[8]) while(%t), condition=%c, body=%b, metadata={op_name="jit(f)/while" stack_frame_id=1}
  ROOT %fusion.3 = f32[8]{0} fusion(%p), calls=%f, metadata={op_name="jit(f)/fwd_position/dot" stack_frame_id=1}
}
"""
    sources = step_profile.op_sources(text)
    assert sources["fusion.3"] == ("jit(f)/fwd_position/dot", "/a/collision_convex.py", "_sat_gaussmap", 836)
    assert "w" not in sources  # a container op's events span its body's
    assert step_profile.scope_of(*sources["fusion.3"][:2]) == "collision_convex.py"
    mjx_op = ("jit(f)/vmap(step)/forward/fwd_position/dot", "/x/mujoco/mjx/_src/a.py")
    assert step_profile.scope_of(*mjx_op) == "fwd_position"
