"""Student inference on one CPU core, as the robot computer runs it (NumPy, no JAX in the loop).

Per tick: grow the student's tactile cloud from a 1062-taxel frame (`--active` taxels in contact),
build the frame (features), run the network on the last frames (a recurrent student's GRU
too). Metrics: student_step_ms (median and p99 of the whole tick), student_act_ms (the network
alone). Goal: under 5 ms per step (a 50 Hz frame is 20 ms). `--distill-config` picks the student
(a configs/ distill file's `student`: distill, distill_memory, distill_recurrent); `--runtime onnx`
runs the network in ONNX Runtime (one intra-op thread) from `deploy.onnx_export`, the features in NumPy.
`--guard`: the artefact carries the contact reflexes (`distill.with_guard`), applied after the network
(NumPy runtime; ONNX holds the network alone).

  OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/student_speed.py [--distill-config distill_recurrent]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core, before NumPy starts its BLAS

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np  # noqa: E402
from _common import emit  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--active", type=int, default=40, help="taxels in contact per frame")
    ap.add_argument("--distill-config", default="distill")
    ap.add_argument("--runtime", choices=["numpy", "onnx"], default="numpy")
    ap.add_argument("--guard", action="store_true", help="the student with its guard (NumPy runtime)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.guard and args.runtime != "numpy":
        raise SystemExit("--guard times the NumPy runtime (the ONNX graph is the network alone)")
    import jax

    from tactful_jax.agents import distill as ds
    from tactful_jax.cli.config import load_config
    from tactful_jax.deploy import student as nps
    from tactful_jax.envs import BinSearchEnv

    env = BinSearchEnv(load_config("paper"))
    cfg = load_config(args.distill_config, cls=ds.DistillConfig).student
    student = ds.with_guard(env, ds.make_student(env, cfg)) if args.guard else ds.make_student(env, cfg)
    with tempfile.TemporaryDirectory() as tmp:
        ds.export(tmp, env, student, ds.init_params(student, jax.random.PRNGKey(0)))
        s = nps.load_artefact(tmp)
        if args.runtime == "onnx":
            import onnxruntime as ort

            from tactful_jax.deploy.onnx_export import to_onnx

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = opts.inter_op_num_threads = 1
            session = ort.InferenceSession(str(to_onnx(s, tmp)), opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    cloud, history, memory = s.new_cloud(), s.new_history(), s.new_memory()
    state = {"h": np.zeros((1, 1, s.recurrent), np.float32)}

    def act(window):
        if args.runtime == "numpy":
            return s.act(window, memory)
        if not s.recurrent:
            return session.run(None, {"window": window})[0]
        a, state["h"] = session.run(None, {"window": window, "h": state["h"]})
        return a

    lo, hi = np.asarray(s.config["workspace_lower"]), np.asarray(s.config["workspace_upper"])
    tick_ms, act_ms = [], []
    for _ in range(args.ticks):
        counts = np.zeros(1062, np.float32)
        counts[rng.choice(1062, args.active, replace=False)] = rng.uniform(100, 3000, args.active)
        taxels = rng.uniform(lo + 0.05, hi - 0.05, (1062, 3)).astype(np.float32)
        t0 = time.perf_counter()
        cloud.update(counts, taxels)
        f = s.frame(taxels[0], np.array([0.0, 1.0, 0.0, 0.0]), np.zeros(6), np.zeros(6), counts, cloud)
        window = history.push(f)
        t1 = time.perf_counter()
        act(window)
        t2 = time.perf_counter()
        tick_ms.append((t2 - t0) * 1e3)
        act_ms.append((t2 - t1) * 1e3)
    runtime = "numpy " + np.__version__ if args.runtime == "numpy" else "onnxruntime " + ort.__version__
    fields = dict(batch=1, frames=cfg.frames, frame_offsets=list(s.offsets), hidden=list(cfg.hidden),
                  recurrent=cfg.recurrent, distill_config=args.distill_config, inputs=s.frames * s.frame_size,
                  active_taxels=args.active, threads=1, cpu=platform.processor() or platform.machine(),
                  cloud_points_at_end=cloud.count, runtime=runtime, guard=s.guard is not None)  # fmt: skip
    emit("student_speed", "student_step_ms", round(float(np.median(tick_ms)), 4), "ms", args.out, stat="median",
         **fields)  # fmt: skip
    emit("student_speed", "student_step_ms", round(float(np.percentile(tick_ms, 99)), 4), "ms", args.out, stat="p99",
         **fields)  # fmt: skip
    emit("student_speed", "student_act_ms", round(float(np.median(act_ms)), 4), "ms", args.out, stat="median",
         **fields)  # fmt: skip


if __name__ == "__main__":
    main()
