#!/usr/bin/env bash
# MuJoCo Warp for the device, in two carry-sized parts: warp-lang's wheel is 150 MB (warp.so alone
# 288 MB), over the 64 MiB one device call carries. Writes .warp/a/part-00 and .warp/b/part-01, an
# xz tarball of warp-lang (less warp-clang.so, its CPU compiler, which warp loads only if present,
# and its examples) and mujoco-warp, split in two. On the device (see `gpu_run.sh warp`):
#   call 1, carry [".warp/a"]:          mkdir -p /tmp/warp && cp .warp/a/part-00 /tmp/warp/
#   call 2, carry [".warp/b", ".whl"]:  TACTFUL_COMMIT=<sha> bash benchmarks/gpu_run.sh warp
# on the same warm machine (call 2 within its idle time), as /tmp/warp does not outlive it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
t=$(mktemp -d)
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 \
  -d "$t" "warp-lang==${WARP_VERSION:-1.20.1}" "mujoco-warp==${MUJOCO_WARP_VERSION:-4.0.0}"
"$PY" -m pip install -q --no-deps --no-compile --target "$t/site" "$t"/*.whl
rm -rf "$t/site/warp/bin/warp-clang.so" "$t/site/warp/examples" "$t/site/bin"
tar -C "$t/site" -cf - . | xz -9 -T2 > "$t/warp.tar.xz"
split -n 2 -d "$t/warp.tar.xz" "$t/part-"
rm -rf .warp && mkdir -p .warp/a .warp/b
mv "$t/part-00" .warp/a/ && mv "$t/part-01" .warp/b/
sha256sum "$t/warp.tar.xz" | cut -d' ' -f1 > .warp/b/sha256
rm -rf "$t"
du -b .warp/a/part-00 .warp/b/part-01
