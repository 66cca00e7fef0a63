"""benchmarks/repeat_runs.py: the run-to-run spread by hand on three runs of four scenes (one folder
gzipped, as committed), runs of other scenes and too few runs refused."""

import gzip
import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import repeat_runs  # noqa: E402

S, T = "success", "timeout"
TARGETS = ["cube", "deformed_cup", "cube", "deformed_cylinder"]
# (ended, steps, points) of each scene: run 1 and 2 in folder a (methods h, h_x), run 3 in folder b (h)
R1 = [(S, 10, 1), (S, 20, 2), (T, 30, 3), (T, 40, 4)]
R2 = [(S, 10, 1), (T, 25, 2), (T, 30, 3), (T, 40, 4)]
R3 = [(S, 10, 9), (S, 20, 2), (S, 35, 3), (T, 41, 4)]


def _lines(run, targets=TARGETS):
    return [json.dumps({"episode": i, "target": targets[i], "ended": [e], "steps": n, "points": k,
                        "init_distance_m": 0.4 + 0.01 * i}) + "\n" for i, (e, n, k) in enumerate(run)]  # fmt: skip


def _folders(tmp_path, r3_targets=TARGETS):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "episodes_h.jsonl").write_text("".join(_lines(R1)))
    (a / "episodes_h_x.jsonl").write_text("".join(_lines(R2)))
    with gzip.open(b / "episodes_h.jsonl.gz", "wt") as f:
        f.writelines(_lines(R3, r3_targets))
    return a, b


def test_the_spread_of_three_runs_matches_the_hand_count(tmp_path):
    a, b = _folders(tmp_path)
    out = tmp_path / "rows.jsonl"
    argv = ["--dir", str(a), "--dir", str(b), "--method", "h", "--method", "h_x", "--device", "gpu:X", "--commit", "c"]
    assert repeat_runs.main([*argv, "--out", str(out)]) == 0
    rows = {r["metric"]: r for r in map(json.loads, out.open())}
    assert rows["success_mean"]["runs"] == [f"{a}:h", f"{a}:h_x", f"{b}:h"]
    assert all(r["batch"] == 4 and r["device"] == "gpu:X" and r["commit"] == "c" for r in rows.values())
    want = {
        "success_mean": 0.5, "success_std": 0.25, "success_min": 0.25, "success_max": 0.75,  # rates 2/4, 1/4, 3/4
        # success agrees on scenes 0, 2, 3 (runs 1, 2), 0, 1, 3 (1, 3) and 0, 3 (2, 3)
        "pair_agreement": (3 / 4 + 3 / 4 + 2 / 4) / 3,
        # identical: scenes 0, 2, 3 (1, 2); 1 only (1, 3: scene 0's points, 2's outcome, 3's steps differ); none (2, 3)
        "identical_episodes": (3 / 4 + 1 / 4 + 0) / 3,
        # run 3 won scenes 1 and 2 from run 2 and lost none: p = 2 / 2**2; the other pairs split 1 / 0
        "min_pair_mcnemar_p": 0.5,
        "scenes_always_won": 1 / 4, "scenes_never_won": 1 / 4, "scenes_mixed": 2 / 4,  # wins per scene 3, 2, 1, 0
    }  # fmt: skip
    assert set(rows) == set(want)
    for metric, value in want.items():
        np.testing.assert_allclose(rows[metric]["value"], value, rtol=1e-12, err_msg=metric)


def test_runs_of_other_scenes_or_too_few_runs_are_refused(tmp_path):
    a, b = _folders(tmp_path, r3_targets=["cube", "deformed_cup", "deformed_cup", "deformed_cylinder"])
    common = ["--device", "gpu:X", "--commit", "c"]
    with pytest.raises(ValueError, match="episode 2 of h is another scene"):
        repeat_runs.main(["--dir", str(a), "--dir", str(b), "--method", "h", *common])
    with pytest.raises(SystemExit):  # one run of h_x alone
        repeat_runs.main(["--dir", str(a), "--method", "h_x", *common])
    with pytest.raises(SystemExit):  # b has no h_x
        repeat_runs.main(["--dir", str(a), "--dir", str(b), "--method", "h_x", *common])
    with pytest.raises(ValueError, match="at least 2"):
        repeat_runs.spread([[]])


def test_a_method_both_plain_and_gzipped_in_one_folder_is_refused(tmp_path):
    a, _ = _folders(tmp_path)
    with gzip.open(a / "episodes_h.jsonl.gz", "wt") as f:
        f.writelines(_lines(R3))
    with pytest.raises(ValueError, match="episodes of h twice"):
        repeat_runs.main(["--dir", str(a), "--method", "h", "--method", "h_x", "--device", "gpu:X", "--commit", "c"])


def test_a_methods_repeats_in_a_folder_are_its_runs_in_order(tmp_path):
    # tactful eval --repeats: h, h_repeat_1 and h_repeat_2 in one folder (h_repeat_10 would come after 2)
    a = tmp_path / "a"
    a.mkdir()
    for name, run in (("h", R1), ("h_repeat_2", R3), ("h_repeat_1", R2), ("hx_repeat_1", R3)):
        (a / f"episodes_{name}.jsonl").write_text("".join(_lines(run)))
    out = tmp_path / "rows.jsonl"
    argv = ["--dir", str(a), "--method", "h", "--device", "gpu:X", "--commit", "c", "--out", str(out)]
    assert repeat_runs.main(argv) == 0
    rows = {r["metric"]: r for r in map(json.loads, out.open())}
    assert rows["success_mean"]["runs"] == [f"{a}:h", f"{a}:h_repeat_1", f"{a}:h_repeat_2"]
    np.testing.assert_allclose(rows["identical_episodes"]["value"], (3 / 4 + 1 / 4 + 0) / 3, rtol=1e-12)
    assert repeat_runs.repeats_of(["h"], {"h_repeat_10": 0, "h_repeat_2": 0, "h_repeat_x": 0}) == [
        "h", "h_repeat_2", "h_repeat_10"]  # fmt: skip


# (ended, touched the target) of each scene in three runs: what --outcomes counts, by hand below
O1 = [(S, True), ("safety", True), (T, True), (T, False)]
O2 = [(S, True), (T, True), (T, True), ("misidentified", True)]
O3 = [(S, True), (S, True), (T, True), ("safety", False)]


def test_what_each_kind_of_scene_lost_to_matches_the_hand_count(tmp_path):
    for name, run in (("h", O1), ("h_repeat_1", O2), ("h_repeat_2", O3)):
        lines = [{"episode": i, "target": TARGETS[i], "ended": [e], "steps": 5, "points": 1, "init_distance_m": 0.4,
                  "first_target_point_step": 3 if touched else None, "chamfer_min_m": 0.02}
                 for i, (e, touched) in enumerate(run)]  # fmt: skip
        (tmp_path / f"episodes_{name}.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    out = tmp_path / "rows.jsonl"
    argv = ["--dir", str(tmp_path), "--method", "h", "--device", "gpu:X", "--commit", "c", "--out", str(out)]
    assert repeat_runs.main([*argv, "--outcomes"]) == 0
    rows = [json.loads(x) for x in out.open()]
    got = {(r["scenes"], r["object"], r["metric"], r["outcome"]): (r["value"], r["batch"])
           for r in rows if "scenes" in r}  # fmt: skip
    # wins per scene 3, 1, 0, 0: scene 0 (a cube) always won, 1 (the cup) mixed, 2 (a cube) and 3 (the cylinder) never
    want = {
        ("always_won", "cube"): (1, {"success": 1}, 1.0),
        ("mixed", "deformed_cup"): (1, {"success": 1 / 3, "safety": 1 / 3, "timeout_touched": 1 / 3}, 0.0),
        # scene 2 timed out touching it every run; scene 3 untouched, misidentified, stopped
        ("never_won", "all"): (2, {"timeout_touched": 3 / 6, "timeout_untouched": 1 / 6, "misidentified": 1 / 6,
                                   "safety": 1 / 6}, 1 / 2),
        ("never_won", "cube"): (1, {"timeout_touched": 1}, 1.0),
        ("never_won", "deformed_cylinder"): (1, {"timeout_untouched": 1 / 3, "misidentified": 1 / 3,
                                                 "safety": 1 / 3}, 0.0),
    }  # fmt: skip
    want[("always_won", "all")], want[("mixed", "all")] = want[("always_won", "cube")], want[("mixed", "deformed_cup")]
    expect = {}
    for (k, obj), (n, shares, same) in want.items():
        for name in ("success", "safety", "misidentified", "timeout_touched", "timeout_untouched"):
            expect[(k, obj, "outcome_fraction", name)] = (shares.get(name, 0.0), n)
        expect[(k, obj, "same_outcome_fraction", "all")] = (same, n)
    assert set(got) == set(expect)
    for key, (value, n) in expect.items():
        assert got[key][1] == n, key
        np.testing.assert_allclose(got[key][0], value, rtol=1e-12, err_msg=str(key))
    assert all(r["device"] == "gpu:X" and r["commit"] == "c" and r["method"] == "h" for r in rows)
    out.unlink()
    assert repeat_runs.main(argv) == 0  # without --outcomes: the spread's rows alone
    assert not any("scenes" in json.loads(x) for x in out.open())


def test_outcomes_of_episodes_without_the_touch_fields_are_refused(tmp_path):
    a, b = _folders(tmp_path)
    with pytest.raises(ValueError, match="has no 'first_target_point_step'"):
        repeat_runs.main(["--dir", str(a), "--dir", str(b), "--method", "h", "--device", "gpu:X", "--commit", "c",
                          "--outcomes"])  # fmt: skip
