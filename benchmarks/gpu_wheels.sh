#!/usr/bin/env bash
# Build .whl/ (git-ignored, ~12 MB): the wheels a device call carries, for the GPU machine's
# Python 3.12 (it has JAX with CUDA, flax, optax, orbax, but no MuJoCo). Run here, then pass
# carry [".whl"] to the device call; benchmarks/gpu_*.sh install them into /tmp/site.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 -d .whl \
  "mujoco==4.0.1" "mujoco-core==4.0.1" "mujoco-mjx==3.17.0" trimesh "brax==0.14.2" jaxopt \
  ml_collections  # Brax's PPO trainer imports it (train_speed.py's Brax half failed without it)
# Not glfw or pyopengl (mujoco's requirements, 3.3 MB): mujoco imports its renderers inside
# try/except ImportError, and a device call renders nothing (MUJOCO_GL=disable). Checked here:
# mujoco, mjx and the task import and build with both imports made to fail. Every MB counts:
# the tree (~45 MB) and the wheels travel together under the 64 MiB a call.
# MJX's wheel is 7.3 MB, 6.5 MB of it its own test models (mujoco/mjx/test_data: meshes, textures), which
# only its test utilities and testspeed read: dropped (0.7 MB left), room in the 64 MiB for the tree
python3 - .whl/mujoco_mjx-*.whl <<'PY'  # the one version downloaded above
import os, sys, zipfile
wheel, drop = sys.argv[1], "mujoco/mjx/test_data/"
with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(wheel + ".part", "w", zipfile.ZIP_DEFLATED) as dst:
    for item in src.infolist():
        data = src.read(item)
        if item.filename.endswith(".dist-info/RECORD"):  # its list of files, without the dropped ones
            data = b"".join(line for line in data.splitlines(True) if not line.startswith(drop.encode()))
        if not item.filename.startswith(drop):
            dst.writestr(item, data)
os.replace(wheel + ".part", wheel)
PY
du -sh .whl
