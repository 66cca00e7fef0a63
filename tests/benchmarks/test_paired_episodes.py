"""benchmarks/paired_episodes.py: won/lost by hand, the exact McNemar p against SciPy, the stratified exact p
against every assignment of runs counted (and Fisher's on one scene), repeats as runs, unpaired folders refused."""

import itertools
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


def _brute_stratified_p(tables):
    """Every choice, scene by scene, of which n of its n + m runs are the method's (all equally likely
    under no difference), counted: the doubled smaller tail of the method's total wins at the observed."""
    scenes = []
    for x, n, y, m in tables:
        outcomes = [1] * (x + y) + [0] * (n + m - x - y)
        scenes.append([sum(outcomes[i] for i in pick) for pick in itertools.combinations(range(n + m), n)])
    totals = [sum(c) for c in itertools.product(*scenes)]
    t = sum(x for x, _, _, _ in tables)
    return min(1.0, 2 * min(sum(v <= t for v in totals), sum(v >= t for v in totals)) / len(totals))


def test_the_stratified_exact_p_counts_every_assignment_of_runs_and_is_mcnemar_with_one_run_each():
    rng = np.random.default_rng(0)
    for _ in range(40):  # one run each: McNemar's exact p, to the bit
        tables = [(int(a), 1, int(b), 1) for a, b in rng.integers(0, 2, size=(int(rng.integers(1, 30)), 2))]
        won = sum(x > y for x, _, y, _ in tables)
        lost = sum(x < y for x, _, y, _ in tables)
        assert paired_episodes.stratified_exact(tables) == paired_episodes.mcnemar_exact(won, lost), tables
    for tables in ([(2, 2, 0, 2), (1, 2, 0, 2), (2, 2, 1, 2)], [(1, 1, 0, 3), (1, 1, 1, 3), (0, 1, 3, 3), (1, 1, 0, 3)],
                   [(0, 2, 1, 1), (2, 2, 0, 1), (1, 2, 1, 1), (2, 2, 1, 1)], [(3, 3, 3, 3), (0, 3, 0, 3)],
                   [(3, 3, 0, 3), (2, 3, 0, 2)]):  # fmt: skip
        np.testing.assert_allclose(paired_episodes.stratified_exact(tables), _brute_stratified_p(tables), rtol=1e-12)
    for x, n, y, m in [(3, 4, 0, 4), (1, 3, 2, 2), (0, 5, 4, 6), (2, 4, 2, 4)]:  # one scene: Fisher's exact test
        one_sided = [stats.fisher_exact([[x, n - x], [y, m - y]], alternative=a).pvalue for a in ("less", "greater")]
        np.testing.assert_allclose(paired_episodes.stratified_exact([(x, n, y, m)]), min(1, 2 * min(one_sided)))
    with pytest.raises(ValueError, match="3 of 2"):
        paired_episodes.stratified_exact([(3, 2, 0, 2)])


def test_repeats_are_runs_of_their_method_compared_over_all_runs_of_each_scene(tmp_path):
    s, t = "success", "timeout"
    # the baseline h twice (h, h_repeat_1); x twice; y once; on four scenes
    a = _folder(tmp_path / "a", {"h": [s, t, t, s], "h_repeat_1": [s, s, t, t], "x": [s, s, s, t],
                                 "x_repeat_1": [t, s, s, t], "y": [s, s, s, t]})  # fmt: skip
    b = _folder(tmp_path / "b", {"h": [t, t], "x": [s, t]})  # another seed: one run each
    out = tmp_path / "rows.jsonl"
    argv = ["--dir", str(a), "--dir", str(b), "--baseline", "h", "--device", "gpu:X", "--commit", "c"]
    assert paired_episodes.main([*argv, "--out", str(out)]) == 0
    got = {(r["episodes"], r["method"], r["metric"]): r for r in map(json.loads, out.open())}
    assert {m for _, m, _ in got} == {"x", "y"}  # repeats are no methods of their own
    # x per scene 1/2, 2/2, 2/2, 0/2 against h's 2/2, 1/2, 0/2, 1/2: won scenes 1, 2, lost 0, 3
    assert [got[(str(a), "x", m)]["value"] for m in ("won", "lost")] == [2, 2]
    np.testing.assert_allclose(got[(str(a), "x", "success_rate")]["value"], 5 / 8)
    np.testing.assert_allclose(got[(str(a), "x", "baseline_success_rate")]["value"], 4 / 8)
    x_tables = [(1, 2, 2, 2), (2, 2, 1, 2), (2, 2, 0, 2), (0, 2, 1, 2)]
    np.testing.assert_allclose(got[(str(a), "x", "stratified_p")]["value"], _brute_stratified_p(x_tables))
    assert (str(a), "x", "mcnemar_p") not in got
    assert (got[(str(a), "x", "won")]["runs"], got[(str(a), "x", "won")]["baseline_runs"]) == (2, 2)
    # y, one run, against h's two: 1/1 vs 2/2, 1/1 vs 1/2, 1/1 vs 0/2, 0/1 vs 1/2: won 1, 2, lost 3
    assert [got[(str(a), "y", m)]["value"] for m in ("won", "lost")] == [2, 1]
    y_tables = [(1, 1, 2, 2), (1, 1, 1, 2), (1, 1, 0, 2), (0, 1, 1, 2)]
    np.testing.assert_allclose(got[(str(a), "y", "stratified_p")]["value"], _brute_stratified_p(y_tables))
    assert (got[(str(a), "y", "won")]["runs"], got[(str(a), "y", "won")]["baseline_runs"]) == (1, 2)
    assert got[(str(b), "x", "mcnemar_p")]["value"] == 1.0 and "runs" not in got[(str(b), "x", "won")]
    pooled = f"{a} + {b}"  # the scenes of both: b's scene 0 won, 1 a tie
    assert [got[(pooled, "x", m)]["value"] for m in ("won", "lost")] == [3, 2]
    assert got[(pooled, "x", "won")]["batch"] == 6 and got[(pooled, "x", "won")]["runs"] == [1, 2]
    np.testing.assert_allclose(got[(pooled, "x", "stratified_p")]["value"],
                               _brute_stratified_p([*x_tables, (1, 1, 0, 1), (0, 1, 0, 1)]))  # fmt: skip
    np.testing.assert_allclose(got[(pooled, "x", "success_rate")]["value"], (5 / 2 + 1) / 6)


def test_same_scenes_pools_the_runs_of_separate_calls_and_refuses_other_scenes(tmp_path):
    s, t = "success", "timeout"
    a = _folder(tmp_path / "a", {"h": [s, t, t], "x": [s, s, t]})  # two calls of the same three scenes
    b = _folder(tmp_path / "b", {"h": [s, s, t], "h_repeat_1": [t, t, t], "x": [s, s, s]})
    out = tmp_path / "rows.jsonl"
    argv = ["--same-scenes", "--baseline", "h", "--device", "gpu:X", "--commit", "c1", "c2"]
    assert paired_episodes.main([*argv, "--dir", str(a), "--dir", str(b), "--out", str(out)]) == 0
    got = {r["metric"]: r for r in map(json.loads, out.open())}
    # x 2/2, 2/2, 1/2 against h's 2/3, 1/3, 0/3: won every scene
    assert (got["won"]["value"], got["lost"]["value"], got["won"]["batch"]) == (3, 0, 3)
    assert (got["won"]["runs"], got["won"]["baseline_runs"], got["won"]["same_scenes"]) == (2, 3, True)
    assert (got["won"]["commit"], got["won"]["episodes"], got["won"]["method"]) == ("c1,c2", f"{a} + {b}", "x")
    np.testing.assert_allclose(got["success_rate"]["value"], 5 / 6)
    np.testing.assert_allclose(got["baseline_success_rate"]["value"], 3 / 9)
    np.testing.assert_allclose(
        got["stratified_p"]["value"], _brute_stratified_p([(2, 2, 2, 3), (2, 2, 1, 3), (1, 2, 0, 3)])
    )
    other = _folder(tmp_path / "other", {"h": [s, t, t]}, targets=["deformed_cup", "cube"])
    with pytest.raises(ValueError, match="episode 0 of h is another scene"):
        paired_episodes.main([*argv, "--dir", str(a), "--dir", str(other)])
    with pytest.raises(SystemExit):  # one folder: nothing to pool
        paired_episodes.main(
            ["--same-scenes", "--baseline", "h", "--device", "gpu:X", "--commit", "c", "--dir", str(a)]
        )
