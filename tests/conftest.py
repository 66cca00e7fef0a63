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
