#!/usr/bin/env bash
# GPU pipeline on top of the shipped oriCORN: the estimator's data, DEF continued from the shipped
# estimator weights (NonDM and DETR3D-style trained from scratch beside it), the estimation table,
# and the oracle-perception planning benchmarks on the side. Run it through examples/gpu_job.sh:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_estimator.sh "$OUT" 560
# Stages (minutes from the environment, defaults in brackets):
#   1. TEST scenes, then TRAIN scenes with WORKERS [12] processes for GEN_MINUTES [4]; beside them the
#      oracle ceiling of the estimation table and benchmarks/train_throughput.py; from DEF1_START_MINUTES
#      [1] DEF trains DEF1_MINUTES [3] on the scenes made so far, from INIT_WEIGHTS [assets/estimator]
#      ("" = random)
#   2. DEF DEF2_MINUTES [9] on all scenes at LEARNING_RATE [4e-4], then DEF3_MINUTES [2.5] at
#      FINAL_LEARNING_RATE [1e-4] (resumes); the BASELINES [nondm detr3d] the same two chunks from
#      scratch; beside them motion and grasp benchmarks with oracle states for PLAN_MINUTES [10]
#      FROM_STAGE=2 starts here, on the scenes and checkpoint a stopped run left in runs/
#   3. estimation table: DEF without / with fast refinement (timed alone), DEF at THRESHOLD_LOW [0.2]
#      and the baselines together, EVAL_MINUTES [1] each                     -> results.tgz
# Products (top of runs/results): estimators.tgz (weights folders), def_checkpoint.tgz (resumable),
# results.tgz (every JSON and training log). MODEL=small IMAGE_SIZE=16x28 makes a CPU smoke run.
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
model=${MODEL:-default}
train_cli=(python -m defcorn_agent.cli)
export JAX_COMPILATION_CACHE_DIR=$PWD/runs/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2  # later chunks reuse
nvidia-smi -L > "$logs/device.txt" 2>&1
size=${IMAGE_SIZE:-64x112}
baselines=${BASELINES-nondm detr3d}  # BASELINES="": DEF alone

def_train() {  # variant, minutes, learning rate, extra options
  local variant=$1 minutes=$2 lr=$3; shift 3
  "${train_cli[@]}" estimator --workdir "runs/$variant" --data runs/scenes --variant "$variant" --model "$model" \
    --batch-size "${BATCH:-32}" --minutes "$minutes" --learning-rate "$lr" --log-every 50 --no-progress "$@" \
    >> "$logs/train_$variant.log" 2>&1
}
init=${INIT_WEIGHTS-assets/estimator}
init_options=()
[ -n "$init" ] && init_options=(--init-weights "$init")
if [ "${FROM_STAGE:-1}" = 1 ]; then
  log "1 scenes (${WORKERS:-12} workers, ${GEN_MINUTES:-4} min); oracle ceiling and training throughput beside"
  "${train_cli[@]}" --help > /dev/null  # import once before the workers start
  python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards "${TEST_SHARDS:-4}" --seed 7 \
    --image-size "$size" --workers 2 --no-progress > "$logs/scenes_test.log" 2>&1
  python -m defcorn_env.datagen.cli scenes --out runs/scenes --shards 1000 --image-size "$size" --workers "${WORKERS:-12}" \
    --minutes "${GEN_MINUTES:-4}" --no-progress > "$logs/scenes.log" 2>&1 &
  gen_pid=$!
  { "${eval_cli[@]}" estimation --oracle --data runs/scenes_test --max-scenes 256 --minutes 2 \
      --out "$logs/estimation_oracle.json" > "$logs/eval_oracle.log" 2>&1
    [ -f benchmarks/train_throughput.py ] && timeout 120 python benchmarks/train_throughput.py --model "$model" \
      --seconds "${THROUGHPUT_SECONDS:-15}" --out "$logs/train_throughput.json" > "$logs/train_throughput.log" 2>&1
  } &
  sleep "$(python -c "print(max(0, 60 * ${DEF1_START_MINUTES:-1} - $SECONDS))")"
  log "1b DEF on the scenes made so far (${DEF1_MINUTES:-3} min), from ${init:-random weights}"
  def_train def "${DEF1_MINUTES:-3}" "${LEARNING_RATE:-4e-4}" "${init_options[@]}"
  wait
fi
python -m defcorn_env.datagen.cli report runs/scenes > "$logs/scenes_report.json" 2>&1
log "2 DEF and baselines on all scenes (${DEF2_MINUTES:-9} + ${DEF3_MINUTES:-2.5} min); oracle planning beside"
plan motion --orion-scenes 3 &
plan grasp &
training=()
for variant in def $baselines; do
  start=()  # where DEF starts when stage 1 did not run: INIT_WEIGHTS (a checkpoint in runs/def wins)
  [ "$variant" = def ] && start=("${init_options[@]}")
  { def_train "$variant" "${DEF2_MINUTES:-9}" "${LEARNING_RATE:-4e-4}" "${start[@]}"
    def_train "$variant" "${DEF3_MINUTES:-2.5}" "${FINAL_LEARNING_RATE:-1e-4}"
    "${train_cli[@]}" estimator --workdir "runs/$variant" --export "runs/$variant/weights" --data runs/scenes \
      >> "$logs/train_$variant.log" 2>&1
    cp "runs/$variant/metrics.jsonl" "$logs/metrics_$variant.jsonl"
  } &
  training+=($!)
done
wait "${training[@]}"
tar czf "$res/estimators.tgz.part" $(for v in def $baselines; do echo "runs/$v/weights"; done) && \
  mv "$res/estimators.tgz.part" "$res/estimators.tgz"
tar czf "$res/def_checkpoint.tgz.part" runs/def/checkpoint && mv "$res/def_checkpoint.tgz.part" "$res/def_checkpoint.tgz"

log "3 estimation table"
estimation() {  # name, weights, extra options
  local name=$1 weights=$2; shift 2
  "${eval_cli[@]}" estimation --weights "$weights" --data runs/scenes_test --samples 32 --max-scenes 256 \
    --minutes "${EVAL_MINUTES:-1}" --out "$logs/estimation_$name.json" "$@" > "$logs/eval_$name.log" 2>&1
}
estimation def runs/def/weights
estimation def_fast_refine runs/def/weights --refine-steps 30 --refine-stride 4 --refine-sets 4
estimation def_low_threshold runs/def/weights --threshold "${THRESHOLD_LOW:-0.2}" &
for variant in $baselines; do estimation "$variant" "runs/$variant/weights" & done
wait  # also for the planning benchmarks
log "done"
finish
