#!/usr/bin/env bash
# The whole GPU training pipeline from scratch; run it through examples/gpu_job.sh (see README "GPU"):
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_train.sh "$OUT" 560
# Stages, in order:
#   1. datagen figures (benchmarks/datagen.py)             -> datagen.json
#   2. oriCORN pre-training, beside it the estimator's scenes and the grounding CLIP -> oricorn.tgz, clip.tgz
#   3. collision benchmark alone on the GPU                 -> collision.json
#   4. DEF, NonDM and DETR3D-style side by side, oriCORN held-out accuracy beside them -> estimator.tgz
#   5. estimation benchmark (DEF alone, timed; baselines side by side), grounding benchmark -> results.tgz
# Minutes per stage: ORICORN_MINUTES, CLIP_MINUTES, ESTIMATOR_MINUTES; MODEL=small runs it on a CPU.
set -u
res=${res:-runs/results}
mkdir -p "$res/logs"

pipeline() {
  local model=${MODEL:-default} workers=${WORKERS:-6}
  local eval_main=(python -c 'import sys; from defcorn_agent.cli import eval_main; sys.exit(eval_main())')
  local image_size=${IMAGE_SIZE:-64x112} logs=$res/logs
  log() { echo "[$(date +%T)] $*" >> "$logs/stages.txt"; }
  export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
  nvidia-smi -L > "$logs/device.txt" 2>&1

  log "1 datagen benchmark"
  timeout 200 python benchmarks/datagen.py --minutes "${BENCH_MINUTES:-0.1}" --pair-batch "${PAIR_BATCH:-1024}" \
    --object-chunk 256 --query-chunk 128 --workers "$(( $(nproc) - 1 ))" --out runs/datagen_bench > "$logs/datagen.log" 2>&1
  cp runs/datagen_bench/results.json "$res/datagen.json"

  log "2 oriCORN pre-training; scenes ($workers workers) and CLIP beside"
  CLIP_WORKERS=${CLIP_WORKERS:-6} bash examples/gpu_clip.sh runs "${CLIP_MINUTES:-5.5}" > "$logs/clip.log" 2>&1 &
  local clip_pid=$!
  python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards "${TEST_SHARDS:-4}" --seed 7 \
    --image-size "$image_size" --workers 2 --no-progress > "$logs/scenes_test.log" 2>&1 &
  python -m defcorn_env.datagen.cli scenes --out runs/scenes --shards 400 --image-size "$image_size" --workers "$workers" \
    --minutes "${ORICORN_MINUTES:-4.5}" --no-progress > "$logs/scenes.log" 2>&1 &
  python -m defcorn_agent.cli oricorn --workdir runs/oricorn --minutes "${ORICORN_MINUTES:-4.5}" --model "$model" \
    --batch-size 256 --object-chunk 256 --eval-every 1000 --eval-pairs 2048 --no-progress > "$logs/oricorn_train.log" 2>&1
  python -m defcorn_agent.cli oricorn --workdir runs/oricorn --export runs/oricorn/weights >> "$logs/oricorn_train.log" 2>&1
  tar czf "$res/oricorn.tgz" runs/oricorn
  wait
  [ -d runs/clip_run/clip ] && tar czf "$res/clip.tgz" -C runs clip_run
  python -m defcorn_env.datagen.cli report runs/scenes > "$logs/scenes_report.json" 2>&1

  log "3 collision benchmark (alone on the GPU)"
  python benchmarks/collision.py --weights runs/oricorn/weights --pairs 2048 --out "$res/collision.json" \
    > "$logs/collision.log" 2>&1

  log "4 estimator training: def, nondm, detr3d side by side; oriCORN accuracy beside"
  for variant in def nondm detr3d; do
    python -m defcorn_agent.cli estimator --workdir "runs/$variant" --data runs/scenes --variant "$variant" \
      --model "$model" --oricorn-weights runs/oricorn/weights --minutes "${ESTIMATOR_MINUTES:-3}" --no-progress \
      > "$logs/train_$variant.log" 2>&1 &
  done
  "${eval_main[@]}" oricorn --weights runs/oricorn/weights --pairs 4096 --out "$res/oricorn_eval.json" \
    > "$logs/oricorn_eval.log" 2>&1
  wait
  for variant in def nondm detr3d; do
    python -m defcorn_agent.cli estimator --workdir "runs/$variant" --export "runs/$variant/weights" \
      --data runs/scenes >> "$logs/train_$variant.log" 2>&1
  done
  tar czf "$res/estimator.tgz" runs/def runs/nondm runs/detr3d

  log "5 estimation benchmark (DEF alone, timed; then the baselines side by side), grounding benchmark"
  estimation() {  # variant, minutes (the scenes done by then count)
    "${eval_main[@]}" estimation --weights "runs/$1/weights" --oricorn-weights runs/oricorn/weights \
      --data runs/scenes_test --samples 32 --max-scenes 256 --refine-steps 100 --minutes "$2" \
      --out "$logs/estimation_$1.json" > "$logs/eval_$1.log" 2>&1
  }
  estimation def 1
  estimation nondm 0.7 & estimation detr3d 0.7 & wait
  timeout 120 "${eval_main[@]}" grounding --weights runs/oricorn/weights --clip runs/clip_run/clip \
    --estimator runs/def/weights --data runs/scenes_test --scenes "${GROUNDING_SCENES:-12}" --no-progress \
    --out "$logs/grounding.json" > "$logs/grounding.log" 2>&1
  log "done"
  touch "$res/done"
}

pipeline
