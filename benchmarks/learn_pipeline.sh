#!/usr/bin/env bash
# Ours (the paper's pipeline: heuristic demonstrations -> BC -> PPO from the BC actor -> evaluation)
# in a run folder over as many calls as it takes, each within SECONDS: a call does what is left
# (collect-demos and pretrain-bc once, then PPO until the call's time is nearly up: `train
# --max-minutes`, its checkpoint saved, exit status 3; the next call resumes it), and the evaluation
# once the training is done (its time: benchmarks/train_time.py into RUN_DIR/train_time.jsonl; Table I's
# rows: benchmarks/task_quality.py into RUN_DIR/task_quality.jsonl,
# tables and plots into RUN_DIR/eval_ours/). Exit status 0: all done; 3: call again; else a failure.
#
#   bash benchmarks/learn_pipeline.sh RUN_DIR SECONDS
#
# LEARN_CONFIG (experiment_paper), LEARN_SET (JSON overrides of the first call; a resumed training
# keeps its own; with bc.dagger_rounds the BC stage runs DAgger and is evaluated as bc_dagger beside its
# first fit, bc), LEARN_EVAL_ENVS (0: the config's eval_envs), LEARN_EVAL_BC (set: evaluate the BC
# actor alone too, method bc), LEARN_BC_ONLY (set: no PPO; demonstrations, BC and the BC actor's evaluation
# alone: a BC setting measured in one call), LEARN_PPO_STOP (set: PPO ends at its newest checkpoint, the training time
# and the evaluation follow: what a session whose device time ends first can still measure), LEARN_CACHE
# (the JAX compilation cache, /tmp/jax_cache), PY (python3).
# gpu_run.sh learn calls it on the device.
set -uo pipefail
[ $# -eq 2 ] || { echo "usage: $0 RUN_DIR SECONDS" >&2; exit 2; }
R=$1; L=$2; t0=$SECONDS; PY=${PY:-python3}
MARGIN=60  # seconds kept for the update under way and its checkpoint when the limit comes
left() { echo $((L - (SECONDS - t0))); }
minutes() { awk -v s="$1" 'BEGIN { printf "%.4f", s / 60 }'; }
need() { [ "$(left)" -gt 0 ] || { echo "[learn] out of time before $1: call again"; exit 3; }; }  # timeout 0 = none
TJ=("$PY" -m tactful_jax.cli.main); K=(--cache-dir "${LEARN_CACHE:-/tmp/jax_cache}")
C=(--config "${LEARN_CONFIG:-experiment_paper}" --set "${LEARN_SET:-}")
if [ -n "${LEARN_PPO_STOP:-}" ] && [ ! -f "$R/ppo/experiment.json" ]; then  # before anything runs
  echo "[learn] LEARN_PPO_STOP: no PPO run in $R/ppo to stop" >&2; exit 1
fi
mkdir -p "$R"
if [ ! -f "$R/bc_metrics.jsonl" ]; then
  if [ ! -f "$R/demos.json" ]; then
    need collect-demos; echo "[learn] collect-demos ($(left) s left)"; timeout "$(left)" "${TJ[@]}" collect-demos "${C[@]}" --out "$R" "${K[@]}" || exit 1
  fi
  need pretrain-bc; echo "[learn] pretrain-bc ($(left) s left)"
  timeout "$(left)" "${TJ[@]}" pretrain-bc "${C[@]}" --out "$R" --demos "$R/demos.npz" "${K[@]}"; rc=$?
  # cut off by the call's time: DAgger's fits and rounds done so far are kept, the next call goes on
  [ $rc -ne 124 ] || { echo "[learn] pretrain-bc stopped for time: call again"; exit 3; }
  [ $rc -eq 0 ] || exit 1
fi
METHODS="ours ${LEARN_EVAL_BC:+bc}"
[ -z "${LEARN_BC_ONLY:-}" ] || METHODS=bc  # a later call without it trains PPO from this BC
# with DAgger (bc.dagger_rounds): bc_dagger is the last fit ($R/bc, what PPO starts from), bc the first
# ($R/dagger/bc_0: the paper's BC on the demonstrations alone, the same fit a run without rounds makes)
[ ! -d "$R/dagger/bc_0" ] || METHODS=${METHODS/bc/bc_dagger bc}
if [ -n "${LEARN_PPO_STOP:-}" ] && [ ! -f "$R/ppo/done" ]; then
  echo "[learn] PPO ends at its newest checkpoint (LEARN_PPO_STOP)"; touch "$R/ppo/done"
fi
if [ -z "${LEARN_BC_ONLY:-}" ] && [ ! -f "$R/ppo/done" ]; then
  limit=$(($(left) - MARGIN))
  [ "$limit" -gt 0 ] || { echo "[learn] no time left for PPO this call: call again"; exit 3; }
  if [ -f "$R/ppo/experiment.json" ]; then
    echo "[learn] train --resume (time limit $limit s)"
    timeout "$(left)" "${TJ[@]}" train --out "$R/ppo" --resume --max-minutes "$(minutes $limit)" "${K[@]}"
  else
    echo "[learn] train from the BC actor (time limit $limit s)"
    timeout "$(left)" "${TJ[@]}" train "${C[@]}" --out "$R/ppo" --bc "$R/bc" --max-minutes "$(minutes $limit)" "${K[@]}"
  fi
  rc=$?  # 124: the call's time ran out (SIGTERM: the update under way finished and was saved, then it ended)
  [ $rc -eq 3 ] || [ $rc -eq 124 ] && { echo "[learn] PPO stopped (exit $rc), checkpoint saved: call again"; exit 3; }
  [ $rc -eq 0 ] || exit 1
  touch "$R/ppo/done"
fi
# its training time (to the paper's 77 % on its own episodes, if reached) into $R/train_time.jsonl
if [ -z "${LEARN_BC_ONLY:-}" ] && [ ! -f "$R/train_time.jsonl" ]; then
  rm -f "$R/train_time.jsonl.part"
  "$PY" benchmarks/train_time.py --run "$R/ppo" --method ours --out "$R/train_time.jsonl.part" || exit 1
  mv "$R/train_time.jsonl.part" "$R/train_time.jsonl"
fi
for m in $METHODS; do  # Table I's rows (benchmarks/task_quality.py) into $R/task_quality.jsonl
  case $m in ours) run=$R/ppo ;; bc_dagger) run=$R/bc ;; bc) run=$R/bc; [ ! -d "$R/dagger/bc_0" ] || run=$R/dagger/bc_0 ;; esac
  [ -f "$R/eval_$m/eval_$m.json" ] && continue
  need "eval $m"; echo "[learn] eval $m ($(left) s left)"
  timeout "$(left)" "$PY" benchmarks/task_quality.py --run "$run" --method $m --config "${LEARN_CONFIG:-experiment_paper}" \
    --envs "${LEARN_EVAL_ENVS:-0}" --eval-out "$R/eval_$m" --out "$R/task_quality.jsonl" || exit 1
done
echo "[learn] done: $R/task_quality.jsonl"
