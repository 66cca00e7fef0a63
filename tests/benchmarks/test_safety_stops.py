"""benchmarks/safety_stops.py: how an episode ended, read from the env's outcome metrics by hand."""

import os
import sys

import numpy as np
import pytest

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


def test_taxel_cover_measures_to_the_nearest_facing_taxel_by_hand():
    taxels = np.array([[0.0, 0.0, 0.0], [0.004, 0.0, 0.0], [0.0, -0.02, 0.0]])
    normals = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    pos = np.array([[0.003, 0.002, 0.0], [0.0, -0.008, 0.0], [0.0, 0.0, 0.003], [0.0, 0.0, 0.0]])
    # +y: both +y taxels face it, (0.004, 0, 0) is nearer; -y: only the third faces it (0.012 away), the
    # first is nearer (0.008); +x and a normal 70 degrees off +y face none
    off = np.array([np.sin(np.radians(70)), np.cos(np.radians(70)), 0.0])
    outward = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], off])
    facing, nearest = safety_stops.taxel_cover(pos, outward, taxels, normals)
    np.testing.assert_allclose(facing[:2], [np.hypot(0.001, 0.002), 0.012], rtol=1e-6)
    assert np.isinf(facing[2:]).all()
    np.testing.assert_allclose(nearest, [np.hypot(0.001, 0.002), 0.008, 0.003, 0.0], rtol=1e-6, atol=1e-12)


def test_taxel_cover_tells_the_palms_taxelled_face_from_its_back_in_mujoco():
    """The palm box's faces where MuJoCo C puts them (the scene at rest): its palmar (+y) face carries
    the palm's 8 x 14 taxels, its back none."""
    import mujoco

    from tactful_jax.sim import hand as hand_lib
    from tactful_jax.sim.scene import SceneConfig, make_scene
    from tactful_jax.sim.taxels import make_taxel_model

    scene = make_scene(SceneConfig())
    m = scene.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    tm = make_taxel_model(scene)
    rot = d.xmat[tm.link_body].reshape(-1, 3, 3)
    taxel_pos = d.xpos[tm.link_body] + np.einsum("tij,tj->ti", rot, tm.pos_local_m)
    taxel_normal = np.einsum("tij,tj->ti", rot, tm.normal_local)
    palm = tm.link_index == list(hand_lib.HAND_BODIES).index("palm")
    g = m.geom("palm_g").id
    centre, axes, half = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    faces = np.array([centre + half[1] * axes[:, 1], centre - half[1] * axes[:, 1]])
    outward = np.array([axes[:, 1], -axes[:, 1]])
    facing, nearest = safety_stops.taxel_cover(faces, outward, taxel_pos[palm], taxel_normal[palm])
    assert facing[0] <= safety_stops.TAXELLED_MM * 1e-3
    assert np.isinf(facing[1])
    # the taxels lie on the palmar face: the one nearest its centre is the palm's thickness from the back's
    assert nearest[1] == pytest.approx(np.hypot(nearest[0], 2 * half[1]), abs=5e-4)


def test_motion_names_the_heuristics_move_from_its_state_after_the_step():
    from tactful_jax.agents import heuristic

    assert safety_stops.motion(heuristic.SWEEP, 0, 120, 6) == "sweep"
    # 120 steps over 6 probes: 20 a probe; the step acted on timer - 1
    names = [safety_stops.motion(heuristic.EXPLORE, t, 120, 6) for t in (1, 8, 9, 10, 16, 17, 20, 21, 30, 121)]
    assert names == ["approach", "approach", "descend", "grasp", "grasp", "release", "release", "approach_turn",
                     "grasp_turn", "approach"]  # fmt: skip


def test_met_names_what_a_stops_contact_touched():
    objects = ["cube", "deformed_cylinder", "deformed_cup"]
    assert safety_stops.met("obj1_deformed_cylinder_g0", objects, 1) == "target"
    assert safety_stops.met("obj2_deformed_cup_hull", objects, 1) == "distractor"
    assert safety_stops.met("bin_wall_px", objects, 0) == "wall"
    assert safety_stops.met("bin_floor", objects, 0) == "floor"
    with pytest.raises(ValueError, match="unexpected geom 'palm_g'"):
        safety_stops.met("palm_g", objects, 0)


def _stop(force_n, travel_cos, z, side, depth, rules=("force",)):
    contacts = [{"travel_cos": travel_cos, "depth_mm": depth}] if depth is not None else []
    return {"rules": list(rules), "force_n": force_n, "contacts": contacts, "translate": [0.0, 0.0, z], "side": side}


def test_stop_summary_counts_spikes_driven_and_descending_stops_by_hand():
    rows = [
        _stop([0.0, 0.4, 55.0], 0.9, -0.25, "taxelled", 6.0),  # a spike, driven, descending
        _stop([20.0, 38.0, 41.0], 0.2, -0.25, "untaxelled", 2.0),  # a ramp, descending
        _stop([30.0, 42.0], None, 0.0, "untaxelled", 3.0),  # the hand not translated
        _stop([0.0, 0.0], 0.8, 1.0, None, None, rules=("workspace",)),  # not a force stop
    ]
    s = safety_stops.stop_summary(rows)
    assert s == {"force_stops": 3, "spikes": 1, "driven": 1, "descending": 2, "untaxelled": 2,
                 "median_depth_mm": 3.0, "spike_median_depth_mm": 6.0, "median_peak_n": 42.0,
                 "p90_peak_n": pytest.approx(52.4), "max_peak_n": 55.0}  # fmt: skip
