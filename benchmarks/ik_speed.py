"""The control step's own part on its own: differential IK and the new targets (`sim.apply_action`).

A control step is `apply_action` (clip the action, 3 damped least-squares IK iterations on the
UR10e's DH chain, new mocap pose and hand targets) and then `substeps` physics steps. This times
`apply_action` alone, batched and jitted, on reset states (no physics step is compiled), to tell
how much of a control step is IK. Metric control_part_ms (`part: apply_action`).

It also checks the arm's forward kinematics on the device against float64 NumPy (a GPU may run
float32 matrix products in reduced precision, e.g. TF32): metric fk_error_m, the largest flange
position error over random joint angles.

  python benchmarks/ik_speed.py --batch 16            # CPU
  python benchmarks/ik_speed.py --batch 1024 4096 8192
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, timed  # noqa: E402

from tactful_jax import sim  # noqa: E402
from tactful_jax.sim import ur10e  # noqa: E402


def fk_numpy(q: np.ndarray) -> np.ndarray:
    """[N, 3] flange positions in float64 from the same DH table."""
    t = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
    for i in range(6):
        cq, sq = np.cos(q[:, i]), np.sin(q[:, i])
        ca, sa = np.cos(ur10e.DH_ALPHA_RAD[i]), np.sin(ur10e.DH_ALPHA_RAD[i])
        a, d = ur10e.DH_A_M[i], ur10e.DH_D_M[i]
        z, o = np.zeros_like(q[:, i]), np.ones_like(q[:, i])
        dh = np.stack([np.stack([cq, -sq * ca, sq * sa, a * cq], -1), np.stack([sq, cq * ca, -cq * sa, a * sq], -1),
                       np.stack([z, sa * o, ca * o, d * o], -1), np.stack([z, z, z, o], -1)], -2)  # fmt: skip
        t = t @ dh
    return t[:, :3, 3]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[16])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    scene = sim.make_scene(sim.SceneConfig())
    reset = jax.jit(jax.vmap(lambda k: sim.reset(scene, k)))
    ik = jax.jit(jax.vmap(lambda s, a: sim.apply_action(scene, s, a)))
    for b in args.batch:
        states = reset(jax.random.split(jax.random.PRNGKey(0), b))
        action = jnp.zeros((b, 12)).at[:, 2].set(-0.3).at[:, 3].set(0.5).at[:, 6:].set(0.2)
        compile_s, ik_s, out = timed(ik, states, action, repeats=args.repeats)
        assert bool(jnp.isfinite(out.arm_q).all()), "non-finite IK"
        emit("ik_speed", "control_part_ms", round(ik_s * 1e3, 3), "ms", args.out, batch=b, part="apply_action",
             first_call_s=round(compile_s, 2), ik_iterations=scene.config.ik_iterations)  # fmt: skip
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (4096, 6))
    got = np.asarray(jax.jit(jax.vmap(lambda x: ur10e.flange_pose(x)[0]))(jnp.asarray(q, jnp.float32)))
    err = float(np.linalg.norm(got - fk_numpy(q.astype(np.float32).astype(np.float64)), axis=1).max())
    emit("ik_speed", "fk_error_m", err, "m", args.out, batch=len(q),
         matmul_precision=str(jax.config.jax_default_matmul_precision))  # fmt: skip


if __name__ == "__main__":
    main()
