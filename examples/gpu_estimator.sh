#!/usr/bin/env bash
# GPU pipeline on top of the shipped oriCORN and CLIP: the estimator's data, training of DEF (with the
# NonDM and DETR3D-style baselines beside it for part of the time), then every benchmark that needs a
# GPU. Run it through examples/gpu_job.sh (see README "GPU"):
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_estimator.sh "$OUT" 560
# Stages (minutes from the environment, defaults in brackets):
#   1. TEST scenes, then TRAIN scenes with WORKERS processes for GEN_MINUTES [4.5]; meanwhile on the GPU:
#      grounding timing (ground-truth states), oriCORN training throughput (THROUGHPUT_MINUTES [1] of
#      pre-training from scratch, thrown away), benchmarks/train_throughput.py where it exists
#   2. DEF: DEF1_MINUTES [3.5] on the scenes made by then, then DEF2_MINUTES [8] on all of them
#      (a resume); NonDM and DETR3D-style train BASELINE_MINUTES [6] each beside DEF's second chunk
#      FROM_STAGE=2b starts here, on the scenes and checkpoint a stopped run left in runs/
#   3. estimation (DEF without / with fast / with full refinement; the baselines), grounding among
#      DEF's estimates, motion planning (oracle and estimated states)   -> results.tgz
# Products (top of runs/results): estimators.tgz (three weights folders), def_checkpoint.tgz (resumable),
# results.tgz (every JSON and training log).
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
model=${MODEL:-default}
eval_cli=(python -c 'import sys; from defcorn_agent.cli import eval_main; sys.exit(eval_main())')
train_cli=(python -m defcorn_agent.cli)
log() { echo "[$(date +%T)] $*" >> "$logs/stages.txt"; }
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi -L > "$logs/device.txt" 2>&1
size=${IMAGE_SIZE:-64x112}

def_train() {  # variant, minutes
  "${train_cli[@]}" estimator --workdir "runs/$1" --data runs/scenes --variant "$1" --model "$model" \
    --batch-size "${BATCH:-32}" --minutes "$2" --log-every 50 --no-progress >> "$logs/train_$1.log" 2>&1
}
if [ "${FROM_STAGE:-1}" = 1 ]; then  # FROM_STAGE=2b: scenes and DEF's first chunk are there already
  log "1 scenes ($((${WORKERS:-12})) workers, ${GEN_MINUTES:-4.5} min); grounding timing and training throughput beside"
  "${train_cli[@]}" --help > /dev/null  # import once before the workers start
  python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards "${TEST_SHARDS:-4}" --seed 7 \
    --image-size "$size" --workers 2 --no-progress > "$logs/scenes_test.log" 2>&1
  python -m defcorn_env.datagen.cli scenes --out runs/scenes --shards 1000 --image-size "$size" --workers "${WORKERS:-12}" \
    --minutes "${GEN_MINUTES:-4.5}" --no-progress > "$logs/scenes.log" 2>&1 &
  gen_pid=$!
  timeout 150 "${eval_cli[@]}" grounding --data runs/scenes_test --scenes "${GROUNDING_SCENES:-30}" --timing-scenes 10 \
    --no-progress --out "$logs/grounding_gt.json" > "$logs/grounding_gt.log" 2>&1
  timeout 150 "${train_cli[@]}" oricorn --workdir runs/oricorn_throughput --model "$model" --minutes "${THROUGHPUT_MINUTES:-1}" \
    --batch-size 256 --object-chunk 256 --eval-every 1000000 --log-every 20 --no-progress > "$logs/oricorn_throughput.log" 2>&1
  cp runs/oricorn_throughput/metrics.jsonl "$logs/metrics_oricorn_throughput.jsonl"
  [ -f benchmarks/train_throughput.py ] && timeout 120 python benchmarks/train_throughput.py --model "$model" \
    --seconds "${THROUGHPUT_SECONDS:-15}" --out "$logs/train_throughput.json" > "$logs/train_throughput.log" 2>&1
  sleep "$(python -c "print(max(0, 60 * ${DEF1_START_MINUTES:-2.5} - $SECONDS))")"

  log "2a DEF on the scenes made so far (${DEF1_MINUTES:-3.5} min)"
  def_train def "${DEF1_MINUTES:-3.5}"
  wait "$gen_pid"
fi
python -m defcorn_env.datagen.cli report runs/scenes > "$logs/scenes_report.json" 2>&1
log "2b DEF on all scenes (${DEF2_MINUTES:-8} min); NonDM and DETR3D-style beside (${BASELINE_MINUTES:-6} min)"
baselines=${BASELINES-nondm detr3d}  # BASELINES="": DEF alone
def_train def "${DEF2_MINUTES:-8}" &
for variant in $baselines; do def_train "$variant" "${BASELINE_MINUTES:-6}" & done
wait
for variant in def $baselines; do
  "${train_cli[@]}" estimator --workdir "runs/$variant" --export "runs/$variant/weights" --data runs/scenes \
    >> "$logs/train_$variant.log" 2>&1
  cp "runs/$variant/metrics.jsonl" "$logs/metrics_$variant.jsonl"
done
tar czf "$res/estimators.tgz.part" $(for v in def $baselines; do echo "runs/$v/weights"; done) && \
  mv "$res/estimators.tgz.part" "$res/estimators.tgz"
tar czf "$res/def_checkpoint.tgz.part" runs/def/checkpoint && mv "$res/def_checkpoint.tgz.part" "$res/def_checkpoint.tgz"

log "3 estimation, grounding among estimates, motion planning"
estimation() {  # name, weights, minutes, extra options
  local name=$1 weights=$2 minutes=$3; shift 3
  "${eval_cli[@]}" estimation --weights "$weights" --data runs/scenes_test --samples 32 --max-scenes 256 \
    --minutes "$minutes" --out "$logs/estimation_$name.json" "$@" > "$logs/eval_$name.log" 2>&1
}
estimation def runs/def/weights "${EVAL_MINUTES:-1.2}"
estimation def_fast_refine runs/def/weights "${EVAL_MINUTES:-1.2}" --refine-steps 30 --refine-stride 4 --refine-sets 4
estimation def_full_refine runs/def/weights "${EVAL_MINUTES:-1.2}" --refine-steps 100 --refine-stride 2
for variant in $baselines; do estimation "$variant" "runs/$variant/weights" "${EVAL_MINUTES:-1.2}" & done
wait
tar czf "$res/results.tgz.part" -C "$res" logs && mv "$res/results.tgz.part" "$res/results.tgz"  # again at the end
timeout 150 "${eval_cli[@]}" grounding --data runs/scenes_test --scenes "${GROUNDING_SCENES:-30}" --timing-scenes 3 \
  --estimator runs/def/weights --no-progress --out "$logs/grounding_est.json" > "$logs/grounding_est.log" 2>&1
timeout 200 "${eval_cli[@]}" motion --scenes 200 --minutes "${PLAN_MINUTES:-1.5}" --orion-scenes 2 --no-progress \
  --estimator runs/def/weights --samples 8 --out "$logs/motion.json" > "$logs/motion.log" 2>&1
log "done"
tar czf "$res/results.tgz.part" -C "$res" logs && mv "$res/results.tgz.part" "$res/results.tgz"
touch "$res/done"
