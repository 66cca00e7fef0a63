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
# the tree (~54 MiB on disk at f441ede) and the wheels travel together under the 64 MiB a call.
# MJX's wheel is 7.3 MB, 6.5 MB of it its own test models (mujoco/mjx/test_data: meshes, textures), which
# only its test utilities and testspeed read: dropped (0.7 MB left), room in the 64 MiB for the tree.
# mujoco-core's docs, headers, test models and tests, the interactive viewer (_simulate), the sysid,
# usd and studio tools (1.5 MB), then the renderer, rollout and batch bindings (_render, _rollout,
# _batch: `import mujoco` skips a missing _render, the others load only with mujoco.rollout and
# mujoco.batch) and the bundled plugins (sensor, sdf, actuator: loaded only if their folder is there,
# and no model here names one), 1.2 MB more: none is imported by `import mujoco`, MJX or this project
# on the device. Dropped since the tree grew to 54 MiB on disk (56ad588: a call with the whole wheels
# was refused as over 64 MiB; the device tool's count matched the files' disk blocks, `du`, not their bytes)
python3 - .whl/mujoco_mjx-*.whl .whl/mujoco_core-*.whl <<'PY'  # the versions downloaded above
import os, re, sys, zipfile
drop = re.compile(r"^mujoco/(mjx/test_data/|doc/|include/|testdata/|sysid/|usd/|studio/|plugin/|"
                  r"(_simulate|_render|_rollout|_batch)\.|[^/]*_test\.py$)")
for wheel in sys.argv[1:]:
    with zipfile.ZipFile(wheel) as src, zipfile.ZipFile(wheel + ".part", "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename.endswith(".dist-info/RECORD"):  # its list of files, without the dropped ones
                data = b"".join(line for line in data.splitlines(True) if not drop.match(line.decode()))
            if not drop.match(item.filename):
                dst.writestr(item, data)
    os.replace(wheel + ".part", wheel)
PY
du -sh .whl
# What a device call carries with it (the files git tracks or does not ignore, and .whl), in disk blocks,
# as the device tool seemed to count them (a call of 63.6 MiB of bytes, 65.6 MiB of blocks, was refused)
kib=$( { git ls-files -z --cached --others --exclude-standard; find .whl -type f -print0; } \
  | xargs -0 du -k -c 2>/dev/null | awk '$2 == "total" { s += $1 } END { print s }')
awk -v k="$kib" 'BEGIN { printf "a call carries %.1f MiB of 64 (the tree and .whl, in disk blocks)\n", k / 1024 }'
[ "$kib" -le 65536 ] || echo "gpu_wheels.sh: over 64 MiB: a device call would be refused; carry less" >&2
