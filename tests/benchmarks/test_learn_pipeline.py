"""benchmarks/learn_pipeline.sh's control flow (what each call runs, resumes, skips and returns), with a
stand-in for Python (`PY`) that logs its arguments and writes the files each stage leaves."""

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "learn_pipeline.sh"

FAKE = """#!{python}
import json, os, sys
from pathlib import Path
args = sys.argv[1:]
with open(os.environ["FAKE_LOG"], "a") as f:
    f.write(json.dumps(args) + "\\n")
get = lambda flag: args[args.index(flag) + 1]
if args[:2] == ["-m", "tactful_jax.cli.main"]:
    cmd, out = args[2], Path(get("--out"))
    if cmd == "collect-demos":
        out.mkdir(parents=True, exist_ok=True); (out / "demos.json").write_text("{{}}")
    elif cmd == "pretrain-bc":
        if os.environ.get("FAKE_BC_RC"):  # 124: stopped by the call's `timeout`
            sys.exit(int(os.environ["FAKE_BC_RC"]))
        if os.environ.get("FAKE_DAGGER"):  # bc.dagger_rounds: the first fit kept beside the rounds
            (out / "dagger" / "bc_0").mkdir(parents=True, exist_ok=True)
        (out / "bc").mkdir(exist_ok=True); (out / "bc_metrics.jsonl").write_text("{{}}\\n")
    elif cmd == "train":
        out.mkdir(exist_ok=True); (out / "experiment.json").write_text("{{}}")
        sys.exit(int(os.environ.get("FAKE_TRAIN_RC", "0")))
elif args[0].endswith("train_time.py"):
    Path(get("--out")).write_text('{{"metric": "train_minutes"}}\\n')
elif args[0].endswith("task_quality.py"):
    d = Path(get("--eval-out")); d.mkdir(parents=True, exist_ok=True)
    (d / f"eval_{{get('--method')}}.json").write_text("[]")
    with open(get("--out"), "a") as f:
        f.write(json.dumps({{"method": get("--method"), "run": get("--run")}}) + "\\n")
"""


def _call(tmp_path, run, **env):
    fake = tmp_path / "fake_python"
    if not fake.exists():
        fake.write_text(FAKE.format(python=sys.executable))
        fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    log = tmp_path / "calls.jsonl"
    log.unlink(missing_ok=True)
    full = {k: v for k, v in os.environ.items() if not k.startswith("LEARN_")}
    full.update(PY=str(fake), FAKE_LOG=str(log), **env)
    p = subprocess.run(["bash", str(SCRIPT), str(run), "600"], env=full, capture_output=True, text=True)
    calls = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return p, calls


def _stages(calls):
    return [c[2] if c[0] == "-m" else Path(c[0]).name for c in calls]


def test_a_run_trains_resumes_and_is_evaluated_once_trained(tmp_path):
    run = tmp_path / "run"
    p, calls = _call(tmp_path, run, FAKE_TRAIN_RC="3")  # PPO stops at the call's limit, checkpoint saved
    assert p.returncode == 3, p.stdout + p.stderr
    assert _stages(calls) == ["collect-demos", "pretrain-bc", "train"]
    assert calls[2][calls[2].index("--bc") + 1] == str(run / "bc") and "--resume" not in calls[2]
    p, calls = _call(tmp_path, run)  # the next call resumes PPO, which ends; then its time and Table I's rows
    assert p.returncode == 0, p.stdout + p.stderr
    assert _stages(calls) == ["train", "train_time.py", "task_quality.py"]
    assert "--resume" in calls[0] and "--bc" not in calls[0]
    assert (run / "ppo" / "done").exists() and (run / "train_time.jsonl").exists()
    rows = [json.loads(line) for line in (run / "task_quality.jsonl").read_text().splitlines()]
    assert rows == [{"method": "ours", "run": str(run / "ppo")}]
    p, calls = _call(tmp_path, run)  # all done: nothing runs again
    assert p.returncode == 0 and calls == []


def test_learn_bc_only_evaluates_the_bc_actor_and_a_later_call_trains_ppo_from_it(tmp_path):
    run = tmp_path / "run"
    p, calls = _call(tmp_path, run, LEARN_BC_ONLY="1")
    assert p.returncode == 0, p.stdout + p.stderr
    assert _stages(calls) == ["collect-demos", "pretrain-bc", "task_quality.py"]
    rows = [json.loads(line) for line in (run / "task_quality.jsonl").read_text().splitlines()]
    assert rows == [{"method": "bc", "run": str(run / "bc")}]
    assert not (run / "ppo").exists() and not (run / "train_time.jsonl").exists()
    p, calls = _call(tmp_path, run, LEARN_BC_ONLY="1")  # done: nothing runs again
    assert p.returncode == 0 and calls == []
    p, calls = _call(tmp_path, run, LEARN_EVAL_BC="1")  # PPO from that BC; its evaluation is kept
    assert p.returncode == 0, p.stdout + p.stderr
    assert _stages(calls) == ["train", "train_time.py", "task_quality.py"]
    assert calls[0][calls[0].index("--bc") + 1] == str(run / "bc")
    assert json.loads((run / "task_quality.jsonl").read_text().splitlines()[-1])["method"] == "ours"


def test_learn_ppo_stop_evaluates_the_newest_checkpoint(tmp_path):
    run = tmp_path / "run"
    p, calls = _call(tmp_path, run, LEARN_PPO_STOP="1")  # nothing to stop yet: a clear error, nothing run
    assert p.returncode == 1 and "no PPO run" in p.stderr and calls == []
    p, _ = _call(tmp_path, run, FAKE_TRAIN_RC="3")
    assert p.returncode == 3
    p, calls = _call(tmp_path, run, LEARN_PPO_STOP="1", LEARN_EVAL_BC="1")
    assert p.returncode == 0, p.stdout + p.stderr
    assert _stages(calls) == ["train_time.py", "task_quality.py", "task_quality.py"]  # no training
    assert [c[c.index("--method") + 1] for c in calls[1:]] == ["ours", "bc"]
    assert "LEARN_PPO_STOP" in p.stdout


def test_dagger_bc_stopped_for_time_is_called_again_then_both_fits_are_evaluated(tmp_path):
    """A pretrain-bc cut off by the call's time (`timeout`: 124) asks for another call (3), not a failure;
    a failing one is a failure (1). With DAgger's folder, LEARN_BC_ONLY evaluates the last fit as bc_dagger
    ($R/bc) and the first, on the demonstrations alone, as bc ($R/dagger/bc_0)."""
    run = tmp_path / "run"
    p, calls = _call(tmp_path, run, LEARN_BC_ONLY="1", FAKE_BC_RC="124")
    assert p.returncode == 3 and "pretrain-bc stopped for time" in p.stdout, p.stdout + p.stderr
    assert _stages(calls) == ["collect-demos", "pretrain-bc"]
    p, calls = _call(tmp_path, run, LEARN_BC_ONLY="1", FAKE_BC_RC="2")
    assert p.returncode == 1 and _stages(calls) == ["pretrain-bc"]
    p, calls = _call(tmp_path, run, LEARN_BC_ONLY="1", FAKE_DAGGER="1")
    assert p.returncode == 0, p.stdout + p.stderr
    assert _stages(calls) == ["pretrain-bc", "task_quality.py", "task_quality.py"]
    rows = [json.loads(line) for line in (run / "task_quality.jsonl").read_text().splitlines()]
    assert rows == [{"method": "bc_dagger", "run": str(run / "bc")},
                    {"method": "bc", "run": str(run / "dagger" / "bc_0")}]  # fmt: skip
