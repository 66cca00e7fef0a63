#!/usr/bin/env bash
# One device call: compile the task step and its parts at 4096 scenes under config variants, all at
# once (benchmarks/task_compile.py, COMPILE_S each), with an XLA dump of the default scoring; then
# time the task step (task_speed.py, warm from the persistent cache) for the first variant whose step
# compiled. Usage (device tool, carry .whl): TACTFUL_COMMIT=<sha> bash benchmarks/gpu_compile.sh
set -uo pipefail
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=disable XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=/tmp/jcache
OUT=${OUT:-/tmp/out}; B=benchmarks/task_compile.py; L=${COMPILE_S:-200}
nvidia-smi --query-gpu=name --format=csv,noheader
declare -A SET=([default]='{}' [tiled]='{"chamfer_chunk": 256}' [whole]='{"per_object": false}')
python3 $B --config paper --batch 4096 --limit $L --out $OUT/task_compile.jsonl > /tmp/a.log 2>&1 &
python3 $B --config paper --batch 4096 --limit $L --parts score step --variant tiled "${SET[tiled]}" \
  --variant whole "${SET[whole]}" --out $OUT/task_compile.jsonl > /tmp/b.log 2>&1 &
(XLA_FLAGS=--xla_dump_to=/tmp/dump JAX_COMPILATION_CACHE_DIR= timeout $L python3 $B --config paper --batch 4096 \
  --only score '{}' > /tmp/c.log 2>&1) &
wait
grep -vh Warn /tmp/a.log /tmp/b.log | grep -v '^{' | tail -20
f=$(ls -S /tmp/dump/*after_optimizations.txt 2>/dev/null | head -1); [ -n "$f" ] && gzip -c "$f" > $OUT/score_after_opt.txt.gz
for v in default tiled whole; do
  if grep -q "\"part\": \"step\", \"variant\": \"$v\"" <(grep '"timed_out": false' $OUT/task_compile.jsonl); then
    unset XLA_PYTHON_CLIENT_PREALLOCATE
    timeout ${TASK_S:-250} python3 benchmarks/task_speed.py --config paper --batch 4096 --parts --set "${SET[$v]}" \
      --out $OUT/task_speed.jsonl
    break
  fi
done
