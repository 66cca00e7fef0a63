"""The student artefact as an ONNX graph (`tactful export-student --onnx`), for robot computers
that run ONNX Runtime (or TensorRT) rather than NumPy.

Built from the NumPy artefact alone (`deploy.student`), so it is the same network: Gemm + Relu
hidden layers, for a recurrent student ONNX's own GRU operator (gates reordered from the artefact's
r, z, n to ONNX's z, r, h; `linear_before_reset=1`, PyTorch's cell), then Gemm + Tanh.

Graph (batch 1, one tick):
  inputs   window [frames, frame_size] float32 (the `FrameHistory` window), and for a recurrent
           student h [1, 1, H] (zeros at the episode's start);
  outputs  action [1, 12] in [-1, 1], and for a recurrent student h_out [1, 1, H] (the next tick's h).

The features (cloud, frame) stay in NumPy (`NumpyStudent.frame`): they are a few hundred
operations of bookkeeping, not the network. Needs the `onnx` package (the `onnx` extra); the tests
check ONNX Runtime's outputs against the NumPy student.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tactful_jax.deploy.student import NumpyStudent

OPSET = 17


def to_onnx(student: NumpyStudent, path) -> Path:
    """Write `student` as an ONNX model at `path` (a file, or a folder: `student.onnx` in it)."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("ONNX export needs the onnx package: pip install 'tactful_jax[onnx]'") from e

    path = Path(path)
    if path.suffix != ".onnx":
        path.mkdir(parents=True, exist_ok=True)
        path = path / "student.onnx"
    inits, nodes = [], []

    def const(name: str, value) -> str:
        inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    n_in = student.frames * student.frame_size
    nodes.append(helper.make_node("Reshape", ["window", const("flat_shape", np.array([1, n_in], np.int64))], ["x0"]))
    x = "x0"
    body = student.layers[:-1]
    for i, (w, b) in enumerate(body):
        nodes.append(helper.make_node("Gemm", [x, const(f"w{i}", w.astype(np.float32)),
                                               const(f"b{i}", b.astype(np.float32))], [f"z{i}"]))  # fmt: skip
        nodes.append(helper.make_node("Relu", [f"z{i}"], [f"x{i + 1}"]))
        x = f"x{i + 1}"
    inputs = [helper.make_tensor_value_info("window", TensorProto.FLOAT, [student.frames, student.frame_size])]
    outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 12])]
    if student.gru is not None:
        n_h, g = student.recurrent, student.gru

        def zrh(a: np.ndarray) -> np.ndarray:  # the artefact's r, z, n blocks (last axis) as ONNX's z, r, h
            r, z, n = np.split(np.asarray(a, np.float32), 3, axis=-1)
            return np.concatenate([z, r, n], axis=-1)

        w = zrh(g["gru_wi"]).T[None]  # [1, 3H, E]
        r = zrh(g["gru_wh"]).T[None]  # [1, 3H, H]
        bias = np.concatenate([zrh(g["gru_bi"]), zrh(g["gru_bh"])])[None]  # [1, 6H]
        e = body[-1][0].shape[1] if body else n_in
        nodes.append(helper.make_node("Reshape", [x, const("seq_shape", np.array([1, 1, e], np.int64))], ["seq"]))
        gru_in = ["seq", const("gru_w", w), const("gru_r", r), const("gru_b", bias), "", "h"]  # "": sequence_lens
        nodes.append(helper.make_node("GRU", gru_in, ["", "h_out"], hidden_size=n_h, linear_before_reset=1))
        nodes.append(helper.make_node("Reshape", ["h_out", const("h_shape", np.array([1, n_h], np.int64))], ["hx"]))
        x = "hx"
        inputs.append(helper.make_tensor_value_info("h", TensorProto.FLOAT, [1, 1, n_h]))
        outputs.append(helper.make_tensor_value_info("h_out", TensorProto.FLOAT, [1, 1, n_h]))
    w, b = student.layers[-1]
    nodes.append(helper.make_node("Gemm", [x, const("w_out", w.astype(np.float32)),
                                           const("b_out", b.astype(np.float32))], ["logits"]))  # fmt: skip
    nodes.append(helper.make_node("Tanh", ["logits"], ["action"]))
    graph = helper.make_graph(nodes, "tactful_student", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="tactful_jax")
    model.ir_version = 8  # readable by ONNX Runtime >= 1.10
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


__all__ = ["OPSET", "to_onnx"]
