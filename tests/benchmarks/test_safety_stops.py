"""benchmarks/safety_stops.py: how an episode ended, read from the env's outcome metrics by hand."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import safety_stops  # noqa: E402


def test_how_ended_names_the_first_outcome_set_and_none_without_one():
    names = ["success", "failure_safety", "timeout", "none", "success", "failure_misidentified", "unstable"]
    m = {k: np.zeros(len(names), np.float32) for k in safety_stops.ENDINGS}
    for i, k in enumerate(names):
        if k != "none":
            m[k][i] = 1.0
    m["failure_safety"][4] = 1.0  # succeeded and stopped on the same step: a success
    assert [safety_stops.how_ended(m, i) for i in range(len(names))] == names
