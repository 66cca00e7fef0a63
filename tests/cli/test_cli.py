import pytest

from tactful_jax.cli.main import main


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("demo", "rollout", "build-assets", "ablate", "collect-demos", "train", "eval"):
        assert cmd in out


@pytest.mark.parametrize(
    "argv,message",
    [
        (["demo", "--objects", "cube", "teapot"], "unknown object name"),
        (["demo", "--batch", "0"], "--batch must be >= 1"),
        (["rollout", "--set", '{"horizn": 3}'], "unknown config key 'horizn'"),
        (["rollout", "--config", "nope"], "named configs"),
        (["rollout", "--set", '{"target": "sphere"}'], "not in the scene"),
        (["eval", "--run", "heuristic", "--objects", "torus", "sphere", "torus"], "names ['torus'] more than once"),
        (["eval", "--sweep", '[{"explor": 240}]'], "unknown heuristic field(s) ['explor']"),
        (["eval", "--sweep", "[]"], "--sweep must be a non-empty JSON list"),
        (["eval", "--sweep", '[{"explore_steps": 0}]'], "heuristic.explore_steps must be >= 1"),
        (["eval", "--sweep", "[{}]"], "tunings repeat"),
        (["eval", "--run", "runs/x", "--sweep", '[{"stall_steps": 80}]'], "--sweep evaluates tunings of the heuristic"),
        (["eval", "--sweep", '[{"sweep_height_m": 0.05}]'], "differs from the first in ['sweep_height_m']"),
        (["eval", "--repeats", "0"], "--repeats must be an integer >= 1"),
        (["eval", "--run", "runs/x", "--repeats", "2"], "--repeats evaluates tunings of the heuristic"),
        (["train", "--max-minutes", "-1"], "--max-minutes must be >= 0"),
        (["ablate", "--max-minutes", "-5"], "--max-minutes must be >= 0"),
    ],
)
def test_bad_input_is_a_clear_error_not_a_trace(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_manifest_commit_says_when_the_tree_is_dirty(tmp_path, monkeypatch):
    import subprocess

    from tactful_jax.provenance import code_revision as _commit

    monkeypatch.delenv("TACTFUL_COMMIT", raising=False)
    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True,  # noqa: E731
                                    text=True).stdout.strip()  # fmt: skip
    git("init", "-q")
    (tmp_path / "f.py").write_text("a = 1\n")
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "r.jsonl").write_text("{}\n")
    git("add", "f.py", "benchmarks")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    head = git("rev-parse", "HEAD")
    assert _commit(tmp_path) == head
    (tmp_path / "new.py").write_text("untracked files do not count\n")
    assert _commit(tmp_path) == head
    (tmp_path / "benchmarks" / "results" / "r.jsonl").write_text("{}\n{}\n")
    assert _commit(tmp_path) == head  # a run appending its results does not make its code dirty
    (tmp_path / "f.py").write_text("a = 2\n")
    assert _commit(tmp_path) == head + "+dirty"
    monkeypatch.setenv("TACTFUL_COMMIT", "abc")
    assert _commit(tmp_path) == "abc"


def test_every_shipped_config_builds_and_names_what_exists():
    """Each configs/*.json builds into the config class its name says, and what it names (a task
    config, shipped weights) is there: a typo in a shipped recipe fails here, not on a GPU."""
    from tactful_jax.agents.distill import DistillConfig
    from tactful_jax.agents.experiment import ExperimentConfig
    from tactful_jax.cli.config import CONFIG_DIR, load_config
    from tactful_jax.envs import TaskConfig
    from tactful_jax.perception import PerceptionConfig
    from tactful_jax.perception.pretrained import available
    from tactful_jax.perception.sampler import SamplerConfig

    kinds = {"experiment": ExperimentConfig, "perception": PerceptionConfig, "sampler": SamplerConfig,
             "distill": DistillConfig, "smoke": TaskConfig, "paper": TaskConfig}  # fmt: skip
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.json"))
    assert {"smoke", "paper", "perception", "perception_sparse", "experiment_paper"} <= set(names)
    for name in names:
        cls = kinds.get(name.split("_")[0])
        assert cls is not None, f"configs/{name}.json: no config class for this name"
        cfg = load_config(name, cls=cls)
        if cls is ExperimentConfig:
            load_config(cfg.task)
            assert cfg.perception is None or cfg.perception in available(), name
        if cls is PerceptionConfig and cfg.init_from:
            assert cfg.init_from in available(), name


def test_repeats_name_each_run_of_a_tuning_apart_and_keep_its_tuning():
    from tactful_jax.agents import heuristic
    from tactful_jax.cli.learn import repeated_methods, sweep_tunings

    tunings = sweep_tunings(heuristic.HeuristicTuning(), '[{"low_speed": 0.5}]')
    got = repeated_methods(tunings, 3)
    assert [m for m, _ in got] == ["heuristic", "heuristic_low_speed_0.5", "heuristic_repeat_1",
                                   "heuristic_low_speed_0.5_repeat_1", "heuristic_repeat_2",
                                   "heuristic_low_speed_0.5_repeat_2"]  # fmt: skip
    assert [t for _, t in got] == tunings * 3
    assert repeated_methods(tunings, 1) == [(heuristic.label(t), t) for t in tunings]
    for bad in (0, -2, True, 1.5):
        with pytest.raises(ValueError, match="--repeats must be an integer >= 1"):
            repeated_methods(tunings, bad)
