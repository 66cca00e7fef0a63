"""The ablation notebook runs (the small CPU version) and `tactful ablate`'s tables are right."""

import argparse
import csv
import json
import math
import os
from pathlib import Path

import jax
import pytest

from tactful_jax.cli import ablate

ROOT = Path(__file__).resolve().parents[2]


def test_variants_differ_only_in_what_their_table_varies():
    main = {v.name: v for v in ablate.variants("main")}
    assert list(main) == ["heuristic", "bc", "rl_no_bc", "ours"]
    assert not main["rl_no_bc"].from_bc and main["ours"].from_bc and main["ours"].overrides == {}
    rewards = ablate.variants("rewards")
    pairs = [tuple(v.overrides["reward_pair"]) for v in rewards if v.overrides]
    assert sorted(map(sorted, pairs)) == sorted(map(sorted, ablate.PAIRS)) and len(pairs) == 3
    assert all(v.from_bc for v in rewards) and rewards[-1].name == "ours"
    comp = {v.name: v for v in ablate.variants("completion")}
    assert comp["no_completion"].overrides == {"shape_completion": False} and "ours" in comp
    with pytest.raises(ValueError, match="unknown table"):
        ablate.variants("nope")


def test_rl_without_bc_learns_its_normaliser_where_the_others_keep_bcs():
    """A config that keeps BC's normaliser (ppo.update_normalizer false) keeps it for the variants trained
    from BC; RL w/o BC, whose normaliser starts as the identity, updates its own. Other settings stay."""
    args = argparse.Namespace(set=json.dumps({"ppo": {"update_normalizer": False, "num_envs": 8}, "seed": 3}))
    for table in ablate.TABLES:
        for v in ablate.variants(table):
            if v.kind != "ppo":
                continue
            got = json.loads(ablate._set(args, v.overrides))
            assert got["ppo"] == {"update_normalizer": not v.from_bc, "num_envs": 8} and got["seed"] == 3, v.name


def test_table_rows_weight_the_all_row_by_episodes():
    rows = {"ours": [
        {"object": "cube", "episodes": 3, "success_rate": 1 / 3, "chamfer_m": 0.01, "chamfer_std_m": 0.002,
         "init_distance_m": 0.2, "failure_rate": 0.0, "misidentified_rate": 0.0, "safety_rate": 0.0},
        {"object": "cup", "episodes": 1, "success_rate": 1.0, "chamfer_m": None, "chamfer_std_m": None,
         "init_distance_m": 0.4, "failure_rate": 0.0, "misidentified_rate": 0.0, "safety_rate": 0.0},
    ]}  # fmt: skip
    out = ablate.table_rows(rows, {"ours": "Ours"})
    assert [r["object"] for r in out] == ["cube", "cup", "all"]
    total = out[-1]
    assert total["episodes"] == 4 and total["success_rate"] == pytest.approx((1 + 1) / 4)
    assert total["init_distance_m"] == pytest.approx((3 * 0.2 + 0.4) / 4)
    assert total["chamfer_m"] == pytest.approx(0.01)  # only the object with a reconstruction counts
    assert total["chamfer_std_m"] is None


def test_the_tables_split_safety_stops_by_rule(tmp_path):
    # Cube: 2 of 4 episodes stopped, one for force alone, one for force and an arm link in a wall;
    # cup: 1 of 2 stopped for the workspace. Rows without the per-rule rates (older results) show "-".
    base = {"chamfer_m": 0.02, "chamfer_std_m": 0.001, "init_distance_m": 0.3, "misidentified_rate": 0.0}
    rows = {"heuristic": [
        {**base, "object": "cube", "episodes": 4, "success_rate": 0.5, "failure_rate": 0.5, "safety_rate": 0.5,
         "safety_workspace_rate": 0.0, "safety_arm_bin_rate": 0.25, "safety_force_rate": 0.5},
        {**base, "object": "cup", "episodes": 2, "success_rate": 0.5, "failure_rate": 0.5, "safety_rate": 0.5,
         "safety_workspace_rate": 0.5, "safety_arm_bin_rate": 0.0, "safety_force_rate": 0.0},
    ], "old": [{**base, "object": "cube", "episodes": 1, "success_rate": 1.0, "failure_rate": 0.0,
                "safety_rate": 0.0}]}  # fmt: skip
    out = ablate.table_rows(rows, {"heuristic": "Heuristic", "old": "Old"})
    total = out[2]
    assert total["object"] == "all"
    assert [total[f"safety_{k}_rate"] for k in ("workspace", "arm_bin", "force")] == pytest.approx(
        [1 / 6, 1 / 6, 2 / 6]
    )
    md, path_csv = ablate.write_table(out, tmp_path / "t.md", "Table I: methods")
    lines = md.read_text().splitlines()
    assert lines[2].endswith("| Safety stops (workspace / arm-bin / force) |")
    assert lines[4].endswith("| 0.50 (0.00 / 0.50) | 0.00 / 0.25 / 0.50 |")  # cube
    assert lines[6].endswith("| 0.17 / 0.17 / 0.33 |")  # all
    assert lines[7].endswith("| 0.00 (0.00 / 0.00) | - / - / - |")  # old
    with path_csv.open() as fh:
        got = list(csv.DictReader(fh))
    assert [r["safety_force_rate"] for r in got] == ["0.5", "0.0", str(2 / 6), ""]


@pytest.mark.slow
def test_the_notebook_runs_the_small_ablation_and_reuses_it(tmp_path, capsys):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    out = tmp_path / "ablate"
    nb = nbformat.read(ROOT / "notebooks" / "ablation.ipynb", as_version=4)
    os.environ["ABLATION_OUT"] = str(out)
    try:
        nbclient.NotebookClient(nb, timeout=1800, kernel_name="python3",
                                resources={"metadata": {"path": str(ROOT)}}).execute()  # fmt: skip
    finally:
        os.environ.pop("ABLATION_OUT")
    texts = [o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    summary = json.loads([t for t in texts if '"gpu_rows"' in t][-1])
    assert summary["cpu_rows"] > 0  # the committed CPU heuristic rows were read
    with (out / "table_main.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["variant"] for r in rows} == {"heuristic", "bc", "rl_no_bc", "ours"}
    for r in rows:
        assert 0.0 <= float(r["success_rate"]) <= 1.0 and math.isfinite(float(r["init_distance_m"]))
    assert sum(int(r["episodes"]) for r in rows if r["object"] != "all" and r["variant"] == "ours") == 2
    assert (out / "table_main.md").read_text().startswith("### Table I")
    for png in ("chamfer_main.png", "training_chamfer.png"):
        assert (out / png).stat().st_size > 10_000
    metrics = [json.loads(x) for x in (out / "ours" / "metrics.jsonl").read_text().splitlines()]
    assert any(k.startswith("episode_chamfer_m/") for k in metrics[-1])
    # Run again into the same folder: every stage is reused (nothing trained or evaluated again).
    from tactful_jax.cli.main import main

    ppo = {"num_envs": 2, "unroll_length": 2, "num_minibatches": 1, "total_updates": 2}
    small = json.dumps({"demo_envs": 2, "demo_steps": 8, "eval_envs": 2, "eval_steps": 6, "checkpoint_every": 1,
                        "ppo": ppo})  # fmt: skip
    capsys.readouterr()
    assert main(["ablate", "--set", small, "--tables", "main", "--out", str(out), "--cache-dir", ""]) == 0
    assert "[ablate]" not in capsys.readouterr().err
    # The same variants in a bin of held-out objects: only evaluated (trained in the config's bin),
    # into their own folder, whose table names those objects.
    args = ["ablate", "--set", small, "--tables", "main", "--out", str(out), "--objects", "sphere", "torus"]
    assert main([*args, "--cache-dir", jax.config.jax_compilation_cache_dir]) == 0
    stages = [line for line in capsys.readouterr().err.splitlines() if line.startswith("[ablate]")]
    assert len(stages) == 4 and all(line.startswith("[ablate] eval") for line in stages), stages
    held = out / "evals_sphere+torus"
    with (held / "table_main.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["variant"] for r in rows} == {"heuristic", "bc", "rl_no_bc", "ours"}
    assert {r["object"] for r in rows} <= {"sphere", "torus", "all"}
    assert (held / "table_main.md").read_text().startswith("### Table I: methods (bin: sphere, torus)")
    assert json.loads((held / "ablation.json").read_text())["main"]["csv"] == str(held / "table_main.csv")
    assert main(["ablate", "--tables", "main", "--out", str(out), "--objects", "teapot"]) == 2
    assert "unknown object name(s) ['teapot']" in capsys.readouterr().err
    assert main(["ablate", "--tables", "main", "--out", str(out), "--objects", "sphere", "torus", "sphere"]) == 2
    assert "names ['sphere'] more than once" in capsys.readouterr().err
    assert main(["ablate", "--tables", "main,nope", "--out", str(out)]) == 2
    assert "known ['main', 'rewards', 'completion']" in capsys.readouterr().err
