"""The learning pipeline end to end on CPU: demos -> BC -> PPO (with resume) -> eval."""

import json
import math
import shutil

import jax
import numpy as np
import pytest
from PIL import Image

from tactful_jax import checkpoints
from tactful_jax.agents.ppo import minutes_to_target
from tactful_jax.cli.main import main as _main
from tactful_jax.sim.objects import PAPER_OBJECTS

CACHE = jax.config.jax_compilation_cache_dir  # the tests' (set in conftest.py); the notebook's too


def main(argv):
    """The CLI with the tests' compilation cache: the ablation notebook test runs the same programs after this."""
    return _main([*argv, "--cache-dir", CACHE])


SMALL = json.dumps({"demo_envs": 2, "demo_steps": 8, "eval_envs": 2, "eval_steps": 6,
                    "ppo": {"num_envs": 2, "unroll_length": 2, "num_minibatches": 1, "total_updates": 2},
                    "checkpoint_every": 1})  # fmt: skip


def _image_size(path):
    im = np.asarray(Image.open(path).convert("RGB"))
    assert im.std() > 1.0, f"{path} is blank"
    return im.shape[1], im.shape[0]


def test_a_fresh_training_that_would_keep_the_identity_normaliser_is_refused(tmp_path, capsys):
    """`ppo.update_normalizer` false keeps the starting normaliser: BC's with --bc, else the identity, which
    would leave the observations unnormalised. Refused before anything is built or written."""
    frozen = json.dumps(dict(json.loads(SMALL), ppo={**json.loads(SMALL)["ppo"], "update_normalizer": False}))
    assert main(["train", "--set", frozen, "--out", str(tmp_path / "ppo")]) == 2
    assert "ppo.update_normalizer false" in capsys.readouterr().err and not (tmp_path / "ppo").exists()


@pytest.mark.slow
def test_demos_bc_ppo_resume_eval(tmp_path, capsys):
    out = str(tmp_path / "exp")
    assert main(["collect-demos", "--set", SMALL, "--out", out]) == 0
    demos = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert demos["samples"] > 0
    assert main(["pretrain-bc", "--set", SMALL, "--out", out, "--demos", f"{out}/demos.npz"]) == 0
    bc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert math.isfinite(bc["train_loss"]) and math.isfinite(bc["val_loss"])
    run = f"{out}/ppo"
    # A time limit stops the training after the update that passes it, its checkpoint saved (update 1,
    # though checkpoints come every 5 updates here), exit status 3; --resume goes on (below).
    small_every_5 = json.dumps(dict(json.loads(SMALL), checkpoint_every=5))
    assert main(["train", "--set", small_every_5, "--out", run, "--bc", f"{out}/bc", "--max-minutes", "1e-9"]) == 3
    got = capsys.readouterr()
    assert "stopped after update 1 of 2 (--max-minutes 1e-09), checkpoint saved" in got.err
    assert json.loads(got.out.strip().splitlines()[-1])["updates"] == 1
    assert [json.loads(x)["update"] for x in open(f"{run}/metrics.jsonl")] == [1]
    # A second fresh start into the same folder would lose the run: refused.
    assert main(["train", "--set", SMALL, "--out", run]) == 2
    assert "already holds checkpoints" in capsys.readouterr().err
    assert main(["train", "--out", run, "--resume", "--set", json.dumps({"ppo": {"total_updates": 3}})]) == 0
    capsys.readouterr()
    lines = [json.loads(x) for x in open(f"{run}/metrics.jsonl")]
    assert [r["update"] for r in lines] == [1, 2, 3]
    assert checkpoints.latest_step(run) == 3
    assert all(math.isfinite(r["policy_loss"]) and math.isfinite(r["reward_per_step"]) for r in lines)
    # the rollout's own means, from the bin-search env's per-step metrics (every step, no episode need end)
    assert all(0 <= r["rollout_contact_frac"] <= 1 and r["rollout_points"] >= 0 for r in lines)
    assert all(math.isfinite(r[f"rollout_{k}"]) for k in ("r_explore", "r_recon", "voxels_visited") for r in lines)
    # train_s goes on from the stopped command's (its compile too) and the device is named
    t = [r["train_s"] for r in lines]
    assert 0 < t[0] < t[1] < t[2] and all(r["device"] == "cpu:cpu" and r["episodes_ended"] >= 0 for r in lines)
    # each command's first update says what came before it and what it took (compile included); a command's time
    # is more than those two, and the resumed command's (update 2) adds to the first's
    assert [("startup_s" in r, "first_update_s" in r) for r in lines] == [(True, True), (True, True), (False, False)]
    assert all(r["startup_s"] > 0 and r["first_update_s"] > 0 for r in lines[:2])
    assert lines[0]["startup_s"] + lines[0]["first_update_s"] <= t[0]
    assert t[0] + lines[1]["startup_s"] + lines[1]["first_update_s"] <= t[1]
    assert minutes_to_target(lines, target=1.0, window=1)["minutes_total"] == pytest.approx(t[2] / 60)
    assert _image_size(f"{run}/training_curves.png")[0] > 300
    for who, method in ((run, "ours"), (f"{out}/bc", "bc"), ("heuristic", "heuristic")):
        args = ["eval", "--run", who, "--method", method, "--out", out]
        if who == "heuristic":
            args += ["--set", SMALL]
        assert main(args) == 0
        rows = json.loads(capsys.readouterr().out)
        assert rows and all(r["method"] == method and 0.0 <= r["success_rate"] <= 1.0 for r in rows)
        assert sum(r["episodes"] for r in rows) == 2
        assert all(math.isfinite(r["init_distance_m"]) for r in rows)
        assert all(r["bin"] == list(PAPER_OBJECTS) and not r["held_out"] for r in rows)
        assert _image_size(f"{out}/chamfer_{method}.png")[0] > 300 and _image_size(f"{out}/eval_{method}.png")[0] > 100
        curve = np.load(f"{out}/chamfer_{method}.npy")
        assert curve.shape[0] == 2 and 1 <= curve.shape[1] <= 6  # [episodes, steps]
        episodes = [json.loads(x) for x in open(f"{out}/episodes_{method}.jsonl")]
        assert [e["episode"] for e in episodes] == [0, 1] and all(e["target"] in PAPER_OBJECTS for e in episodes)
        assert sorted(e["target"] for e in episodes) == sorted(r["object"] for r in rows for _ in range(r["episodes"]))
        assert all(1 <= e["steps"] <= 6 and math.isfinite(e["link_force_max_n"]) for e in episodes)
    # The heuristic and a tuning of it on the same 2 scenes, each twice over, in one rollout (eval --sweep
    # --repeats 2): the experiment's own part is the plain evaluation above, episode by episode, the tuning's
    # episodes are of the same scenes, and on this CPU each repeat is its first run to the bit.
    assert main(["eval", "--run", "heuristic", "--set", SMALL, "--sweep", '[{"low_speed": 0.5}]', "--repeats", "2",
                 "--out", f"{out}/sweep"]) == 0  # fmt: skip
    swept_methods = ("heuristic", "heuristic_low_speed_0.5", "heuristic_repeat_1", "heuristic_low_speed_0.5_repeat_1")
    assert {r["method"] for r in json.loads(capsys.readouterr().out)} == set(swept_methods)
    plain = [json.loads(x) for x in open(f"{out}/episodes_heuristic.jsonl")]
    for first in swept_methods[:2]:
        again = open(f"{out}/sweep/episodes_{first}_repeat_1.jsonl").read()
        assert again == open(f"{out}/sweep/episodes_{first}.jsonl").read(), first
        np.testing.assert_array_equal(np.load(f"{out}/sweep/chamfer_{first}_repeat_1.npy"),
                                      np.load(f"{out}/sweep/chamfer_{first}.npy"))  # fmt: skip
    for method in ("heuristic", "heuristic_low_speed_0.5"):
        swept = [json.loads(x) for x in open(f"{out}/sweep/episodes_{method}.jsonl")]
        assert [e["target"] for e in swept] == [e["target"] for e in plain], method
        assert [e["init_distance_m"] for e in swept] == pytest.approx([e["init_distance_m"] for e in plain], abs=1e-6)
    outcome = lambda rows: [(e["steps"], e["points"], e["ended"]) for e in rows]  # noqa: E731
    assert outcome(json.loads(x) for x in open(f"{out}/sweep/episodes_heuristic.jsonl")) == outcome(plain)
    np.testing.assert_allclose(np.load(f"{out}/sweep/chamfer_heuristic.npy"), np.load(f"{out}/chamfer_heuristic.npy"),
                               rtol=1e-5, equal_nan=True)  # fmt: skip
    # The trained run in a bin of held-out objects (its own task otherwise): the rows name them.
    assert main(["eval", "--run", run, "--objects", "sphere", "torus", "--out", f"{out}/held_out"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["object"] for r in rows} <= {"sphere", "torus"} and sum(r["episodes"] for r in rows) == 2
    assert all(r["bin"] == ["sphere", "torus"] and r["held_out"] for r in rows)
    assert main(["eval", "--run", run, "--objects", "teapot"]) == 2
    assert "unknown object name(s) ['teapot']" in capsys.readouterr().err
    assert main(["eval", "--run", str(tmp_path / "nothing")]) == 2
    assert "not a training or BC run" in capsys.readouterr().err


@pytest.mark.slow
def test_dagger_rounds_label_the_bc_actors_states_and_resume_round_by_round(tmp_path, capsys):
    """`bc.dagger_rounds`: after BC on the demonstrations, a round of 2 scenes (beta 0: the BC actor
    drives both, the heuristic labels every step), then BC on both parts. A second command restores
    every kept fit and round (nothing rolled out again); a changed setting is refused; one more round
    goes on from the kept ones."""
    out = tmp_path / "exp"
    one = json.loads(SMALL) | {"bc": {"dagger_rounds": 1, "dagger_beta": 0.0, "epochs": 2}}
    assert main(["collect-demos", "--set", SMALL, "--out", str(out)]) == 0
    capsys.readouterr()
    bc = ["pretrain-bc", "--out", str(out), "--demos", str(out / "demos.npz")]
    assert main([*bc, "--set", json.dumps(one)]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["dagger_rounds"] == 1 and got["dagger_fit"] == 1 and math.isfinite(got["val_loss"])
    rows = [json.loads(x) for x in open(out / "dagger_metrics.jsonl")]
    assert [(r["round"], r["beta"], r["expert_driven"]) for r in rows] == [(1, 0.0, 0)]
    assert 2 <= rows[0]["learner_samples"] == rows[0]["samples"] <= 16 and rows[0]["success_expert_driven"] is None
    assert rows[0]["loss_on_learner_states"] > 0 and math.isfinite(rows[0]["loss_on_learner_states"])
    fits = [json.loads(x) for x in open(out / "bc_metrics.jsonl")]
    assert [r["dagger_fit"] for r in fits] == [1, 1]  # the log is the last fit's (2 epochs)
    parts = fits[-1]["val_loss_parts"]  # the demonstrations', round 1's (None: none held out of it)
    assert len(parts) == 2 and all(p is None or (p > 0 and math.isfinite(p)) for p in parts), parts
    assert "val_loss_parts" not in fits[0] and "val_loss_parts" not in json.loads(
        open(out / "dagger" / "bc_0.jsonl").readlines()[-1])  # fmt: skip
    for f in ("bc_0", "bc_1", "round_1.npz", "experiment.json"):
        assert (out / "dagger" / f).exists(), f
    assert main([*bc, "--set", json.dumps(one)]) == 0
    err = capsys.readouterr().err
    assert "BC fit 0 restored" in err and "round 1's samples loaded" in err and "BC fit 1 restored" in err
    assert len(open(out / "dagger_metrics.jsonl").readlines()) == 1  # not rolled out again
    other = one | {"bc": one["bc"] | {"dagger_beta": 0.5}}
    assert main([*bc, "--set", json.dumps(other)]) == 2
    assert "holds DAgger rounds of another setting (differs in ['bc'])" in capsys.readouterr().err
    two = one | {"bc": one["bc"] | {"dagger_rounds": 2}}
    assert main([*bc, "--set", json.dumps(two)]) == 0
    err = capsys.readouterr().err
    assert "BC fit 1 restored" in err and "BC fit 2 restored" not in err
    rows = [json.loads(x) for x in open(out / "dagger_metrics.jsonl")]
    assert [(r["round"], r["expert_driven"]) for r in rows] == [(1, 0), (2, 0)]
    assert [json.loads(x)["dagger_fit"] for x in open(out / "bc_metrics.jsonl")] == [2, 2]
    assert len(json.loads(open(out / "bc_metrics.jsonl").readlines()[-1])["val_loss_parts"]) == 3
    # bc.dagger_warm_start: the same rounds (copied, their setting made the warm one's), the fits after the
    # first from the last for dagger_warm_epochs (1), with the first fit's normaliser kept
    warm_out, warm = tmp_path / "warm", two | {"bc": two["bc"] | {"dagger_warm_start": True, "dagger_warm_epochs": 1}}
    shutil.copytree(out, warm_out)
    for f in ("bc_1", "bc_2"):
        shutil.rmtree(warm_out / "dagger" / f)
        (warm_out / "dagger" / f"{f}.jsonl").unlink()
    saved = json.loads((warm_out / "dagger" / "experiment.json").read_text())
    saved["bc"] |= {"dagger_warm_start": True, "dagger_warm_epochs": 1}
    (warm_out / "dagger" / "experiment.json").write_text(json.dumps(saved))
    bc_warm = ["pretrain-bc", "--out", str(warm_out), "--demos", str(warm_out / "demos.npz")]
    assert main([*bc_warm, "--set", json.dumps(warm)]) == 0
    err = capsys.readouterr().err
    assert "BC fit 0 restored" in err and "round 2's samples loaded" in err and "BC fit 1 restored" not in err
    assert [json.loads(x)["dagger_fit"] for x in open(warm_out / "bc_metrics.jsonl")] == [2]  # 1 epoch
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.cli.config import load_config
    from tactful_jax.cli.learn import _bc_init, _env, _networks

    exp = load_config("experiment_smoke", json.loads(SMALL), cls=ExperimentConfig)
    nets = _networks(_env(exp), exp)
    norm = {f: _bc_init(str(warm_out / "dagger" / f), nets)[1] for f in ("bc_0", "bc_2")}
    jax.tree.map(np.testing.assert_array_equal, norm["bc_2"], norm["bc_0"])
    fresh = _bc_init(str(out / "dagger" / "bc_2"), nets)[1]  # a fresh refit's normaliser is the new data's
    assert not np.allclose(fresh.mean, norm["bc_0"].mean)
