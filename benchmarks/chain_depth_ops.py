"""Which MJX stage carries the depth regression: time each stage on a bare hinge chain.

Usage: python benchmarks/chain_depth_ops.py DEPTH [DEPTH ...]
Prints one JSON line per (depth, stage) with the jitted stage's compile and run time.
"""

import os
import sys
import time
from importlib.metadata import version

sys.path.insert(0, os.path.dirname(__file__))

import jax
import mujoco
from _common import emit
from mujoco import mjx
from mujoco.mjx._src import passive, smooth


def chain(n: int) -> str:
    body = "".join(
        '<body pos="0 0 -0.1"><joint axis="0 1 0" damping="1"/>'
        '<geom type="capsule" fromto="0 0 0 0 0 -0.1" size="0.01" contype="0" conaffinity="0"/>'
        for _ in range(n)
    )
    return f"<mujoco><worldbody>{body}{'</body>' * n}</worldbody></mujoco>"


STAGES = {
    "kinematics": smooth.kinematics,
    "com_pos": smooth.com_pos,
    "com_vel": smooth.com_vel,
    "crb": smooth.crb,
    "factor_m": smooth.factor_m,
    "rne": smooth.rne,
    "passive": passive.passive,
    "step": mjx.step,
}


def main() -> None:
    out_path = os.environ.get("TACTFUL_OUT")
    for depth in [int(a) for a in sys.argv[1:]]:
        m = mujoco.MjModel.from_xml_string(chain(depth))
        mx = mjx.put_model(m)
        d = mjx.forward(mx, mjx.make_data(mx)) if depth < 8 else mjx.make_data(mx)
        for name, fn in STAGES.items():
            f = jax.jit(fn)
            t0 = time.perf_counter()
            out = f(mx, d)
            jax.block_until_ready(out)
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            out = f(mx, d)
            jax.block_until_ready(out)
            run_ms = (time.perf_counter() - t0) * 1e3
            emit("chain_depth_ops", "stage_ms", round(run_ms, 3), "ms", out_path, compile_s=round(compile_s, 2),
                 stage=name, depth=depth, xla_flags=os.environ.get("XLA_FLAGS", ""),
                 mujoco=mujoco.__version__, mujoco_mjx=version("mujoco-mjx"))  # fmt: skip


if __name__ == "__main__":
    main()
