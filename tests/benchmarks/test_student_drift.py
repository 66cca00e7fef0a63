"""benchmarks/student_drift.py: its per-bucket figures by hand, the student's outputs against NumPy."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import student_drift  # noqa: E402

from tactful_jax.deploy import student as nps  # noqa: E402


def test_drift_rows_by_hand():
    label = np.zeros((2, 30, 12), np.float32)
    label[:, :10, :3] = -1.0  # the teacher descends diagonally at full speed for 10 steps
    label[:, :, 6] = 0.5
    student = label.copy()
    student[:, :10, :3] = -0.5  # half its speed
    student[0, 10:, 0] = 0.2  # then drifting in x where the teacher stands (scene 0)
    mask = np.ones((2, 30), bool)
    mask[1, 12:] = False  # scene 1 ended at step 12
    rows = student_drift.drift_rows(student, label, mask, edges=(0, 10, 20, 50, 100))
    assert [r["steps"] for r in rows] == [[0, 10], [10, 20], [20, 50]]  # nothing in [50, 100)
    first, second, third = rows
    assert first["samples"] == 20 and second["samples"] == 12 and third["samples"] == 10
    np.testing.assert_allclose(first["action_mse"], 3 * 0.25 / 12, rtol=1e-6)
    np.testing.assert_allclose(first["translation_gain"], 0.5, rtol=1e-6)
    np.testing.assert_allclose(first["label_speed"], np.sqrt(3.0), rtol=1e-6)
    np.testing.assert_allclose(second["action_mse"], 10 * 0.04 / (12 * 12), rtol=1e-6)  # 10 of its 12 samples drift
    assert second["translation_gain"] is None and second["label_speed"] == 0.0
    np.testing.assert_allclose(third["action_mse"], 0.04 / 12, rtol=1e-6)


def test_network_outputs_are_the_numpy_students():
    rng = np.random.default_rng(0)
    n_in, n_e, n_h, steps = 7, 5, 4, 6
    layers = [(rng.normal(size=(n_in, n_e)), rng.normal(size=n_e)), (rng.normal(size=(n_h, 12)), rng.normal(size=12))]
    gru = {"gru_wi": rng.normal(size=(n_e, 3 * n_h)), "gru_wh": rng.normal(size=(n_h, 3 * n_h)),
           "gru_bi": rng.normal(size=3 * n_h), "gru_bh": rng.normal(size=3 * n_h)}  # fmt: skip
    layers = [(w.astype(np.float32), b.astype(np.float32)) for w, b in layers]
    gru = {k: v.astype(np.float32) for k, v in gru.items()}
    params = {"layers": [{"w": w, "b": b} for w, b in layers], "gru": gru}
    x = rng.normal(size=(3, steps, n_in)).astype(np.float32)
    got = student_drift.network_outputs(params, x)
    for s in range(3):  # the deployed student's own NumPy cell, step by step from the zero state
        h = np.zeros(n_h, np.float32)
        for t in range(steps):
            e = np.maximum(x[s, t] @ layers[0][0] + layers[0][1], 0.0)
            h = nps.gru_cell(gru, e, h)
            np.testing.assert_allclose(got[s, t], np.tanh(h @ layers[1][0] + layers[1][1]), atol=1e-5)
