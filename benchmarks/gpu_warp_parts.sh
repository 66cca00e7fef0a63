#!/usr/bin/env bash
# MuJoCo Warp for the device, in carry-sized parts: warp-lang's wheel is 150 MB (warp.so alone
# 288 MB), and one device call carries 64 MiB with the tracked tree (~34 MiB) in it. Writes an xz
# tarball of warp-lang (less warp-clang.so, its CPU compiler, which warp loads only if present,
# and its examples) and mujoco-warp, split in three: .warp/p0/part-00, .warp/p1/part-01,
# .warp/p2/part-02 (~27 MB each), and .warp/sha256. On the device, one warm machine, each call
# within the last one's idle time (/tmp/warp does not outlive the machine):
#   calls 1-3, carry [".warp/pN"]:        mkdir -p /tmp/warp && cp .warp/pN/part-* /tmp/warp/
#   call 4, carry [".whl", ".warp/sha256"]: TACTFUL_COMMIT=<sha> bash benchmarks/gpu_run.sh warp
# A fresh machine's first Warp step compiles its kernels (~4 min). With WARP_CACHE_OUT=1 the warp
# job returns the compiled kernels as warp_cache-00, -01, ... (<= 15 MiB each): keep them in
# .warp/kc/ here (like .warp/, ignored: it lasts this checkout), and later machines get them like the parts, before call 4
# (carry [".warp/kc"]: mkdir -p /tmp/warp && cp .warp/kc/warp_cache-* /tmp/warp/); install_warp
# unpacks them into ~/.cache/warp.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
t=$(mktemp -d)
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 \
  -d "$t" "warp-lang==${WARP_VERSION:-1.20.1}" "mujoco-warp==${MUJOCO_WARP_VERSION:-4.0.0}"
"$PY" -m pip install -q --no-deps --no-compile --target "$t/site" "$t"/*.whl
rm -rf "$t/site/warp/bin/warp-clang.so" "$t/site/warp/examples" "$t/site/bin"
tar -C "$t/site" -cf - . | xz -9 -T2 > "$t/warp.tar.xz"
split -n 3 -d "$t/warp.tar.xz" "$t/part-"
rm -rf .warp/p0 .warp/p1 .warp/p2 .warp/sha256 && mkdir -p .warp/p0 .warp/p1 .warp/p2  # .warp/kc stays
for i in 0 1 2; do mv "$t/part-0$i" .warp/p$i/; done
sha256sum "$t/warp.tar.xz" | cut -d' ' -f1 > .warp/sha256
rm -rf "$t"
du -b .warp/p*/part-*
