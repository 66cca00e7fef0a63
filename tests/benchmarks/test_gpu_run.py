"""benchmarks/gpu_run.sh refuses a job it does not know before installing or running anything."""

import os
import re
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu_run.sh"


def _run(tmp_path, *jobs):
    # no .whl here: a script that reached its pip install would fail there with rc 1, not 2
    env = {**os.environ, "OUT": str(tmp_path / "out")}
    return subprocess.run(["bash", str(SCRIPT), *jobs], cwd=tmp_path, env=env, capture_output=True, text=True)


def test_an_unknown_job_exits_2_naming_it_before_anything_runs(tmp_path):
    r = _run(tmp_path, "fitspeed", "heuristc")
    assert r.returncode == 2, r.stderr
    assert "unknown job 'heuristc'" in r.stderr
    assert "pip" not in r.stderr.lower() and not (tmp_path / "out").exists()


def test_every_job_the_script_runs_passes_the_check(tmp_path):
    # the job list is read from the script's own `case` labels: all of them pass and reach pip,
    # which fails here (rc 1: no .whl)
    labels = re.findall(r"^    ([a-z_]+)\)", SCRIPT.read_text(), re.M)
    assert {"ident", "heuristic", "distill", "fitspeed"} <= set(labels)
    r = _run(tmp_path, *labels)
    assert r.returncode == 1 and "unknown job" not in r.stderr, r.stderr
