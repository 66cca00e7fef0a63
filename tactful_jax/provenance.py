"""Which code produced a result: the git revision recorded in manifests and benchmark rows."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def code_revision(cwd: str | Path | None = None) -> str:
    """The git revision of this code (of the repository at `cwd`), with "+dirty" when tracked
    files differ from it (the run's code is then not exactly that commit; results appended under
    benchmarks/results/ by the run itself do not count); the TACTFUL_COMMIT
    environment variable overrides (a device machine's copy has no .git); "unknown" outside git."""
    if os.environ.get("TACTFUL_COMMIT"):
        return os.environ["TACTFUL_COMMIT"]
    git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, check=True,  # noqa: E731
                                    cwd=cwd or Path(__file__).resolve().parent).stdout.strip()  # fmt: skip
    try:
        head = git("rev-parse", "HEAD")
        results = ":(top,exclude)benchmarks/results"
        changed = git("status", "--porcelain", "--untracked-files=no", "--", ":(top)", results)
        return head + ("+dirty" if changed else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def device_name() -> str:
    """The device results are measured on, as JAX names it ("gpu:NVIDIA H200", "cpu:cpu")."""
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}"
