"""Test session setup: CPU XLA flags and the persistent compilation cache, before JAX starts."""

import os
from pathlib import Path

# XLA:CPU's fusion emitters (default since jax 0.7.1) make MJX kinematics exponential in tree depth;
# our scene is shallow, this flag makes compiled CPU code faster still (see README, "CPU speed").
_FLAG = "--xla_cpu_use_fusion_emitters=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)

import pytest  # noqa: E402

_TESTS = Path(__file__).resolve().parent
# Under pytest-xdist (README's test command), a group runs whole on one worker, so a
# module's fixtures compile once. tests/sim shares session fixtures (tests/sim/conftest.py): one
# group. The learning CLI test and the ablation notebook run the same small experiment through the
# CLI, into this cache: one group, the CLI test first, so the notebook finds its programs compiled.
# Groups go out heaviest first (with --no-loadscope-reorder; xdist's default starts the groups with
# the most tests first), so the workers end together (cold-run times: README, "How they run").
_GROUPS = {"sim/": "sim", "cli/test_learn_cli.py": "learn", "notebooks/": "learn"}
_HEAVY_FIRST = ("learn", "deploy/test_deploy.py", "sharding/test_sharding.py", "sim", "envs/test_bin_search.py")


def _group(item) -> str:
    rel = Path(str(item.fspath)).resolve().relative_to(_TESTS).as_posix()
    return next((g for prefix, g in _GROUPS.items() if rel.startswith(prefix)), rel)


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    rank = {g: i for i, g in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(_group(it), len(rank)))  # stable: each group keeps its order
