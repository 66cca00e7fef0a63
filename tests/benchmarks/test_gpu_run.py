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


def _stand_ins(tmp_path):
    """`python3`, `nvidia-smi` that log their arguments and succeed: the script's own control flow runs."""
    bin_dir, log = tmp_path / "bin", tmp_path / "calls.log"
    bin_dir.mkdir()
    for name in ("python3", "nvidia-smi"):
        (bin_dir / name).write_text(f'#!/bin/sh\necho "{name} $*" >> "{log}"\n')
        (bin_dir / name).chmod(0o755)
    return {"PATH": f"{bin_dir}:{os.environ['PATH']}"}, log


def test_distill_goes_on_from_a_run_folder_in_the_tree(tmp_path):
    """DISTILL_RUN_FROM: a committed run folder becomes the (fresh) machine's run folder, which the
    distillation then reads; a folder without a run's experiment.json is refused before anything runs."""
    import shutil
    import uuid

    path, log = _stand_ins(tmp_path)
    config = f"distill_pytest_{uuid.uuid4().hex[:8]}"
    run = Path(f"/tmp/distill_run_{config.removeprefix('distill_')}")  # the script's run folder for this config
    kept = tmp_path / "results" / "raw_distill_x"
    (kept / "rounds").mkdir(parents=True)
    (kept / "experiment.json").write_text("{}")
    (kept / "rounds" / "0.fit").write_text("fit")
    (tmp_path / "out").mkdir()
    env = {**os.environ, **path, "OUT": str(tmp_path / "out"), "DISTILL_CONFIG": config}
    try:
        r = subprocess.run(["bash", str(SCRIPT), "distill"], cwd=tmp_path, capture_output=True, text=True,
                           env={**env, "DISTILL_RUN_FROM": str(kept)})  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert (run / "experiment.json").read_text() == "{}" and (run / "rounds" / "0.fit").read_text() == "fit"
        quality = [c for c in log.read_text().splitlines() if "distill_quality.py" in c]
        assert len(quality) == 1 and f"--run {run} " in quality[0] and f"--distill-config {config} " in quality[0]
        shutil.rmtree(run)
        (kept / "experiment.json").unlink()
        r = subprocess.run(["bash", str(SCRIPT), "distill"], cwd=tmp_path, capture_output=True, text=True,
                           env={**env, "DISTILL_RUN_FROM": str(kept)})  # fmt: skip
        assert r.returncode == 2 and "holds no run (experiment.json)" in r.stderr, r.stderr
        assert not run.exists() and len([c for c in log.read_text().splitlines() if "distill_quality" in c]) == 1
    finally:
        shutil.rmtree(run, ignore_errors=True)


def test_gpu_deterministic_adds_xla_s_deterministic_ops_and_a_bad_value_is_refused(tmp_path):
    path, log = _stand_ins(tmp_path)
    (tmp_path / "bin" / "python3").write_text(f'#!/bin/sh\necho "python3 XLA_FLAGS=[$XLA_FLAGS] $*" >> "{log}"\n')
    env = {**os.environ, **path, "OUT": str(tmp_path / "out"), "XLA_FLAGS": "--xla_cpu_x=1"}
    for value, want in (("1", "[--xla_cpu_x=1 --xla_gpu_deterministic_ops=true]"), ("0", "[--xla_cpu_x=1]")):
        log.unlink(missing_ok=True)
        r = subprocess.run(["bash", str(SCRIPT), "fitspeed"], cwd=tmp_path, capture_output=True, text=True,
                           env={**env, "GPU_DETERMINISTIC": value})  # fmt: skip
        assert r.returncode == 0, r.stderr
        fit = [c for c in log.read_text().splitlines() if "distill_fit_speed.py" in c]
        assert len(fit) == 1 and f"XLA_FLAGS={want} " in fit[0], fit
    log.unlink()
    r = subprocess.run(["bash", str(SCRIPT), "fitspeed"], cwd=tmp_path, capture_output=True, text=True,
                       env={**env, "GPU_DETERMINISTIC": "yes"})  # fmt: skip
    assert r.returncode == 2 and "GPU_DETERMINISTIC must be 0 or 1, not 'yes'" in r.stderr, r.stderr
    assert not log.exists()
