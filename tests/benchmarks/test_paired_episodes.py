"""benchmarks/paired_episodes.py: won/lost by hand, the exact McNemar p against SciPy, unpaired folders refused."""

import json
import os
import sys

import numpy as np
import pytest
from scipy import stats

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))

import paired_episodes  # noqa: E402


@pytest.mark.parametrize("won,lost", [(0, 0), (21, 11), (47, 27), (5, 5), (0, 9), (13, 2)])
def test_exact_mcnemar_is_the_two_sided_binomial_test_of_the_discordant_pairs(won, lost):
    want = 1.0 if won + lost == 0 else stats.binomtest(won, won + lost, 0.5).pvalue
    np.testing.assert_allclose(paired_episodes.mcnemar_exact(won, lost), want, rtol=1e-12)


def _folder(path, outcomes: dict, targets=None):
    path.mkdir()
    for method, ends in outcomes.items():
        with open(path / f"episodes_{method}.jsonl", "w") as f:
            for i, e in enumerate(ends):
                t = (targets or ["cube", "deformed_cup"])[i % 2]
                f.write(json.dumps({"episode": i, "target": t, "ended": [e], "init_distance_m": 0.4 + 0.01 * i}) + "\n")
    return path


def test_rows_count_the_scenes_each_method_won_and_lost_against_the_baseline_and_pool_folders(tmp_path, capsys):
    s, t = "success", "timeout"
    a = _folder(tmp_path / "a", {"heuristic": [s, t, t, s, t], "heuristic_x": [s, s, s, t, t]})
    b = _folder(tmp_path / "b", {"heuristic": [t, t, s], "heuristic_x": [s, t, t], "heuristic_y": [s, s, s]})
    out = tmp_path / "rows.jsonl"
    assert paired_episodes.main(["--dir", str(a), "--dir", str(b), "--device", "gpu:X", "--commit", "c1", "c2",
                                 "--out", str(out)]) == 0  # fmt: skip
    rows = [json.loads(line) for line in out.open()]
    got = {(r["episodes"], r["method"], r["metric"]): r for r in rows}
    # folder a: x won scenes 1, 2 and lost 3; folder b: x won 0, lost 2; y won 0, 1
    assert (got[(str(a), "heuristic_x", "won")]["value"], got[(str(a), "heuristic_x", "lost")]["value"]) == (2, 1)
    assert [got[(str(d), "heuristic_x", "won")]["commit"] for d in (a, b)] == ["c1", "c2"]
    assert (got[(str(b), "heuristic_y", "won")]["value"], got[(str(b), "heuristic_y", "lost")]["value"]) == (2, 0)
    pooled = f"{a} + {b}"
    assert [got[(pooled, "heuristic_x", m)]["value"] for m in ("won", "lost")] == [3, 2]
    assert (got[(pooled, "heuristic_x", "won")]["batch"], got[(pooled, "heuristic_x", "won")]["commit"]) == (8, "c1,c2")
    np.testing.assert_allclose(got[(pooled, "heuristic_x", "success_rate")]["value"], 4 / 8)
    np.testing.assert_allclose(got[(pooled, "heuristic_x", "baseline_success_rate")]["value"], 3 / 8)
    assert (pooled, "heuristic_y", "won") not in got  # only in one folder: no pooled row
    assert all(r["device"] == "gpu:X" and r["baseline"] == "heuristic" for r in rows)


def test_episodes_of_other_scenes_are_refused(tmp_path):
    a = _folder(tmp_path / "a", {"heuristic": ["success", "timeout"]})
    with open(a / "episodes_heuristic_x.jsonl", "w") as f:  # its second scene has another target
        for i, target in enumerate(["cube", "cube"]):
            row = {"episode": i, "target": target, "ended": ["timeout"], "init_distance_m": 0.4 + 0.01 * i}
            f.write(json.dumps(row) + "\n")
    with pytest.raises(ValueError, match="episode 1 of heuristic_x is another scene"):
        paired_episodes.main(["--dir", str(a), "--device", "gpu:X", "--commit", "c"])
    with pytest.raises(SystemExit):  # two commits for one folder
        paired_episodes.main(["--dir", str(a), "--device", "gpu:X", "--commit", "c", "d"])


def test_against_pairs_a_smaller_evaluation_with_the_first_scenes_of_another(tmp_path):
    s, t = "success", "timeout"
    # the baseline's evaluation: 5 scenes of two methods; the other: the first 3 scenes, one method named alike
    ref = _folder(tmp_path / "ref", {"heuristic": [t, s, t, s, s], "heuristic_x": [s, s, s, s, s]})
    new = _folder(tmp_path / "new", {"heuristic": [s, t, s]})
    out = tmp_path / "rows.jsonl"
    args = ["--dir", str(new), "--device", "gpu:A", "--commit", "c2", "--against", str(ref),
            "--against-device", "gpu:B", "--against-commit", "c1"]  # fmt: skip
    assert paired_episodes.main([*args, "--out", str(out)]) == 0
    got = {r["metric"]: r for r in (json.loads(line) for line in out.open())}
    # on scenes 0-2: won 0 and 2, lost 1; the baseline's scenes 3 and 4 are not counted
    assert (got["won"]["value"], got["lost"]["value"], got["won"]["batch"]) == (2, 1, 3)
    np.testing.assert_allclose(got["success_rate"]["value"], 2 / 3)
    np.testing.assert_allclose(got["baseline_success_rate"]["value"], 1 / 3)
    r = got["won"]
    assert (r["device"], r["commit"], r["baseline_device"], r["baseline_commit"]) == ("gpu:A", "c2", "gpu:B", "c1")
    assert (r["episodes"], r["baseline_episodes"], r["method"]) == (str(new), str(ref), "heuristic")
    other = _folder(tmp_path / "other", {"heuristic": [s, t]}, targets=["deformed_cup", "cube"])
    with pytest.raises(ValueError, match="episode 0 of heuristic is another scene"):
        paired_episodes.main(["--dir", str(other), "--device", "gpu:A", "--commit", "c2", "--against", str(ref),
                              "--against-device", "gpu:B", "--against-commit", "c1"])  # fmt: skip
    with pytest.raises(SystemExit):  # the baseline's device and commit are required
        paired_episodes.main(["--dir", str(new), "--device", "gpu:A", "--commit", "c2", "--against", str(ref)])
