"""Taxel sensing cost per control step, and the press-sweep calibration error.

Metrics: taxel_ms (sensing 1062 taxels against every object and the bin, batched), taxel_time_ratio
(taxel_ms over one control step's physics, 10 substeps), taxel_force_rel_err (|taxel sum - MuJoCo C
normal force| / MuJoCo C force on the pressing link, per press depth).

  python benchmarks/taxel_speed.py --batch 16 --press          # CPU
  python benchmarks/taxel_speed.py --batch 1024 4096 8192      # GPU
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, timed  # noqa: E402

from tactful_jax import sim  # noqa: E402
from tactful_jax.sim import press  # noqa: E402
from tactful_jax.sim import taxels as tx  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, nargs="+", default=[16])
    ap.add_argument("--press", action="store_true", help="also run the press-depth calibration sweep")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    scene = sim.make_scene(sim.SceneConfig())
    model = tx.make_taxel_model(scene)
    reset = jax.jit(jax.vmap(lambda k: sim.reset(scene, k)))
    physics = jax.jit(jax.vmap(lambda d: sim.physics_steps(scene, d)))
    sense = jax.jit(jax.vmap(lambda s: tx.sense(model, s.data, sim.object_positions(scene, s),
                                                  sim.object_quats(scene, s))))  # fmt: skip
    for b in args.batch:
        states = reset(jax.random.split(jax.random.PRNGKey(0), b))
        # Lower the hands into the bin first so that sensing sees real contacts.
        data = states.data.replace(mocap_pos=states.data.mocap_pos.at[:, :, 2].add(-0.2))
        _, phys_s, _ = timed(physics, data, repeats=5)
        for _ in range(20):  # 1 s of descent
            data = physics(data)
        states = states.replace(data=data)
        _, taxel_s, reading = timed(sense, states, repeats=10)
        active = float(np.mean(np.sum(np.asarray(reading.force_n) > 0, axis=1)))
        emit("taxel_speed", "taxel_ms", round(taxel_s * 1e3, 3), "ms", args.out, batch=b, taxels=model.num_taxels,
             mean_active_taxels=active)  # fmt: skip
        emit("taxel_speed", "taxel_time_ratio", round(taxel_s / phys_s, 4), "ratio", args.out, batch=b,
             physics_ms=round(phys_s * 1e3, 3), substeps=scene.config.substeps)  # fmt: skip
    if args.press:
        cube = sim.make_scene(sim.SceneConfig(objects=("cube",)))
        cube_model = tx.make_taxel_model(cube)
        depths = np.array([0.5, 1.0, 2.0, 3.0, 4.0]) * 1e-3
        c_datas, batch, n = press.fingertip_press(cube, depths)
        out = jax.jit(jax.vmap(lambda d: sim.physics_steps(cube, d, n)))(batch)
        readings = jax.jit(jax.vmap(lambda d: tx.sense(cube_model, d, *sim.object_poses(cube, d))))(out)
        on_tip = cube_model.link_body == cube.mj_model.body("index_dist").id
        for i, depth in enumerate(depths):
            c_force = press.c_link_normal_force(cube.mj_model, c_datas[i], cube.mj_model.body("index_dist").id)
            total = float(np.asarray(readings.force_n[i])[on_tip].sum())
            emit("taxel_speed", "taxel_force_rel_err", round(abs(total - c_force) / c_force, 5), "ratio", args.out,
                 press_depth_m=float(depth), taxel_sum_n=round(total, 4), mujoco_c_force_n=round(c_force, 4),
                 active_taxels=int(np.sum(np.asarray(readings.force_n[i])[on_tip] > 1e-3)))  # fmt: skip


if __name__ == "__main__":
    main()
