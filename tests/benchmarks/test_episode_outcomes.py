"""benchmarks/episode_outcomes.py: the outcome split, near misses and first-touch medians by hand, pooled
folders, the table on stderr, episodes without the fields refused."""

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import episode_outcomes  # noqa: E402


def _ep(i, target, ended, first=None, cmin=None):
    return {"episode": i, "target": target, "ended": [ended], "init_distance_m": 0.4 + 0.01 * i,
            "first_target_point_step": first, "chamfer_min_m": cmin}  # fmt: skip


SCENES = ["cube", "deformed_cup", "cube", "deformed_cup", "cube", "deformed_cup"]


def _folder(path, outcomes: dict):
    """outcomes: {method: [(ended, first touch step, lowest Chamfer), ...]}, scene i's target SCENES[i]."""
    path.mkdir()
    for method, eps in outcomes.items():
        with open(path / f"episodes_{method}.jsonl", "w") as f:
            for i, (ended, first, cmin) in enumerate(eps):
                f.write(json.dumps(_ep(i, SCENES[i], ended, first, cmin)) + "\n")
    return path


A = {"heuristic": [("success", 100, 0.015), ("timeout", None, None), ("timeout", 300, 0.024),
                   ("timeout", 500, 0.031), ("safety", 40, 0.05), ("misidentified", None, None)],
     "heuristic_x": [("success", 200, 0.018), ("success", 600, 0.019), ("safety", None, None),
                     ("timeout", None, None), ("timeout", None, None), ("timeout", 900, 0.026)]}  # fmt: skip
B = {"heuristic": [("timeout", 700, 0.020), ("success", 50, 0.01)]}


def _rows(out):
    return {(r["episodes"], r["method"], r["object"], r["metric"]): r for r in map(json.loads, out.open())}


def test_rows_split_the_time_outs_by_touch_and_count_near_misses_per_object_and_pooled(tmp_path, capsys):
    a, b = _folder(tmp_path / "a", A), _folder(tmp_path / "b", B)
    out = tmp_path / "rows.jsonl"
    assert episode_outcomes.main(["--dir", str(a), "--dir", str(b), "--device", "gpu:X", "--commit", "c1", "c2",
                                  "--out", str(out), "--markdown"]) == 0  # fmt: skip
    got = _rows(out)
    v = lambda *k: got[k]["value"]  # noqa: E731
    h, a_ = "heuristic", str(a)
    # folder a, heuristic, all 6: one of each but three time-outs, two of them touched
    assert [v(a_, h, "all", f"{k}_fraction") for k in episode_outcomes.OUTCOMES] == [1 / 6, 1 / 6, 1 / 6, 2 / 6, 1 / 6]
    assert v(a_, h, "all", "near_miss_fraction") == 1 / 6  # 0.024 <= 0.025; 0.031 is not
    assert v(a_, h, "all", "timeout_touched_chamfer_min_median_m") == pytest.approx(0.0275)
    assert v(a_, h, "all", "success_first_touch_median_steps") == 100
    assert v(a_, h, "all", "timeout_touched_first_touch_median_steps") == 400
    # its cube scenes 0, 2, 4: success, touched time-out (near), safety; its cups 1, 3, 5
    assert [v(a_, h, "cube", f"{k}_fraction") for k in episode_outcomes.OUTCOMES] == [1 / 3, 1 / 3, 0, 1 / 3, 0]
    assert v(a_, h, "cube", "near_miss_fraction") == 1 / 3
    assert [v(a_, h, "deformed_cup", f"{k}_fraction") for k in episode_outcomes.OUTCOMES] == [0, 0, 1 / 3, 1 / 3, 1 / 3]
    assert v(a_, h, "deformed_cup", "near_miss_fraction") == 0
    assert v(a_, h, "deformed_cup", "success_first_touch_median_steps") is None  # no success among the cups
    assert got[(a_, h, "cube", "success_fraction")]["batch"] == 3 and got[(a_, h, "all", "near_miss_fraction")][
        "batch"] == 6  # fmt: skip
    x = "heuristic_x"
    assert v(a_, x, "all", "timeout_untouched_fraction") == 2 / 6 and v(a_, x, "all", "near_miss_fraction") == 0
    assert v(a_, x, "all", "success_first_touch_median_steps") == 400
    # pooled: only the heuristic is in both folders; 8 episodes, 2 touched time-outs of a + 1 of b
    pooled = f"{a} + {b}"
    assert v(pooled, h, "all", "success_fraction") == 2 / 8 and v(pooled, h, "all", "timeout_touched_fraction") == 3 / 8
    assert v(pooled, h, "all", "near_miss_fraction") == 2 / 8
    assert v(pooled, h, "all", "success_first_touch_median_steps") == 75
    assert (pooled, x, "all", "success_fraction") not in got
    r = got[(pooled, h, "all", "success_fraction")]
    assert (r["batch"], r["commit"], r["device"], r["unit"]) == (8, "c1,c2", "gpu:X", "fraction")
    assert got[(a_, h, "all", "timeout_touched_chamfer_min_median_m")]["unit"] == "m"
    # stdout is JSON lines only; the tables went to stderr
    captured = capsys.readouterr()
    assert all(json.loads(line)["benchmark"] == "episode_outcomes" for line in captured.out.splitlines())
    assert "| heuristic_x | 33.3 % | 16.7 % | 0.0 % | 16.7 % | 33.3 % | 0.0 % |" in captured.err


def test_near_sets_the_near_miss_threshold(tmp_path):
    a = _folder(tmp_path / "a", A)
    out = tmp_path / "rows.jsonl"
    episode_outcomes.main(["--dir", str(a), "--device", "gpu:X", "--commit", "c", "--near", "0.035", "--out", str(out)])
    assert _rows(out)[(str(a), "heuristic", "all", "near_miss_fraction")]["value"] == 2 / 6
    out.unlink()
    episode_outcomes.main(["--dir", str(a), "--device", "gpu:X", "--commit", "c", "--near", "0.024", "--out", str(out)])
    assert _rows(out)[(str(a), "heuristic", "all", "near_miss_fraction")]["value"] == 1 / 6  # reaching it counts


def test_episodes_without_the_touch_fields_and_bad_arguments_are_refused(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    row = {"episode": 0, "target": "cube", "ended": ["timeout"], "init_distance_m": 0.4}
    (a / "episodes_heuristic.jsonl").write_text(json.dumps(row) + "\n")
    with pytest.raises(ValueError, match="heuristic: episode 0 has no 'first_target_point_step'"):
        episode_outcomes.main(["--dir", str(a), "--device", "gpu:X", "--commit", "c"])
    b = _folder(tmp_path / "b", A)
    for bad in (["--near", "0"], ["--commit", "c", "d"]):
        with pytest.raises(SystemExit):
            episode_outcomes.main(["--dir", str(b), "--device", "gpu:X", "--commit", "c", *bad])
    with pytest.raises(ValueError, match="one ending expected"):
        episode_outcomes.outcome({**_ep(0, "cube", "timeout"), "ended": ["timeout", "safety"]})
    with pytest.raises(ValueError, match="ended 'crashed'"):
        episode_outcomes.outcome(_ep(0, "cube", "crashed"))
