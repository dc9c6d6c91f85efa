#!/usr/bin/env bash
# GPU calls of the training pipeline (see README "Training"). On the device:
#   source .gl/activate.sh; bash examples/gpu_train.sh oricorn   "$OUT" 6   # datagen figures, scenes, oriCORN
#   source .gl/activate.sh; bash examples/gpu_train.sh estimator "$OUT" 7   # DEF + NonDM + DETR3D-style, evaluation
# Every stage resumes from runs/ (kept on a warm machine, or carried back) and writes at most 8 files to OUT:
# JSON results, logs.tgz and a tarball of the updated run folders. MODEL=small runs the pipeline on a CPU.
set -u
stage=${1:?usage: gpu_train.sh oricorn|estimator OUT_DIR MINUTES}
out=${2:?usage: gpu_train.sh oricorn|estimator OUT_DIR MINUTES}
minutes=${3:-6}
model=${MODEL:-default}
workers=${WORKERS:-6}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
mkdir -p runs "$out/logs"
log() { echo "[$(date +%T)] $*" | tee -a "$out/logs/stages.txt"; }
nvidia-smi -L 2>/dev/null || true
eval_main=(python -c 'import sys; from defcorn_agent.cli import eval_main; sys.exit(eval_main())')  # defcorn-eval

if [ "$stage" = oricorn ]; then
  log "datagen benchmark"
  timeout 200 python benchmarks/datagen.py --minutes "${BENCH_MINUTES:-0.25}" --pair-batch "${PAIR_BATCH:-1024}" --object-chunk 256 \
    --query-chunk 128 --workers "$(( $(nproc) - 1 ))" --out runs/datagen_bench > "$out/logs/datagen.log" 2>&1
  cp runs/datagen_bench/results.json "$out/datagen.json"
  log "scene generation (background, $workers workers) + oriCORN training ($minutes min)${CLIP_MINUTES:+ + CLIP}"
  if [ -n "${CLIP_MINUTES:-}" ]; then  # the grounding CLIP trains beside (examples/gpu_clip.sh)
    CLIP_WORKERS=${CLIP_WORKERS:-6} bash examples/gpu_clip.sh "$out" "$CLIP_MINUTES" > "$out/logs/clip.log" 2>&1 &
  fi
  python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards "${TEST_SHARDS:-4}" --seed 7 --image-size "${IMAGE_SIZE:-64x112}" \
    --workers 2 --no-progress > "$out/logs/scenes_test.log" 2>&1 &
  python -m defcorn_env.datagen.cli scenes --out runs/scenes --shards 400 --image-size "${IMAGE_SIZE:-64x112}" --workers "$workers" \
    --minutes "$minutes" --no-progress > "$out/logs/scenes.log" 2>&1 &
  python -m defcorn_agent.cli oricorn --workdir runs/oricorn --minutes "$minutes" --model "$model" --batch-size 256 \
    --object-chunk 256 --eval-every 1000 --eval-pairs 2048 --no-progress > "$out/logs/oricorn_train.log" 2>&1
  python -m defcorn_agent.cli oricorn --workdir runs/oricorn --export runs/oricorn/weights >> "$out/logs/oricorn_train.log" 2>&1
  wait
  log "collision benchmark (alone on the GPU)"
  python benchmarks/collision.py --weights runs/oricorn/weights --pairs 2048 --out "$out/collision.json" \
    > "$out/logs/collision.log" 2>&1
  python -m defcorn_env.datagen.cli report runs/scenes > "$out/logs/scenes_report.json" 2>&1
  tar czf "$out/oricorn.tgz" runs/oricorn
  if [ -d "$out/clip_run" ]; then
    rm -rf runs/clip_weights; cp -r "$out/clip_run/clip" runs/clip_weights
    tar czf "$out/clip.tgz" -C "$out" clip_run && rm -r "$out/clip_run"
  fi
elif [ "$stage" = estimator ]; then
  [ -f runs/oricorn/weights/meta.json ] || { echo "runs/oricorn/weights missing: carry runs/oricorn" >&2; exit 3; }
  if [ ! -d runs/scenes ]; then  # a fresh machine: regenerate (the same seeds give the same scenes)
    log "scene regeneration (2 min)"
    python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards "${TEST_SHARDS:-4}" --seed 7 \
      --image-size "${IMAGE_SIZE:-64x112}" --workers 3 --no-progress > "$out/logs/scenes_test.log" 2>&1 &
    python -m defcorn_env.datagen.cli scenes --out runs/scenes --shards 400 --image-size "${IMAGE_SIZE:-64x112}" \
      --workers "$workers" --minutes 2 --no-progress > "$out/logs/scenes.log" 2>&1
    wait
  fi
  log "estimator training: def, nondm, detr3d side by side ($minutes min) + oriCORN accuracy"
  for variant in def nondm detr3d; do
    python -m defcorn_agent.cli estimator --workdir "runs/$variant" --data runs/scenes --variant "$variant" \
      --model "$model" --oricorn-weights runs/oricorn/weights --minutes "$minutes" --no-progress \
      > "$out/logs/train_$variant.log" 2>&1 &
  done
  "${eval_main[@]}" oricorn --weights runs/oricorn/weights --pairs 4096 --out "$out/oricorn_eval.json" > "$out/logs/oricorn_eval.log" 2>&1
  wait
  for variant in def nondm detr3d; do
    python -m defcorn_agent.cli estimator --workdir "runs/$variant" --export "runs/$variant/weights" \
      --data runs/scenes >> "$out/logs/train_$variant.log" 2>&1
  done
  log "DEF evaluation alone on the GPU (timed), then the baselines side by side"
  scenes=${EVAL_SCENES:-64}
  estimation() {  # variant, minutes (then the scenes done so far count)
    "${eval_main[@]}" estimation --weights "runs/$1/weights" --oricorn-weights runs/oricorn/weights --data runs/scenes_test \
      --samples 32 --max-scenes "$scenes" --refine-steps 100 --minutes "$2" --out "$out/logs/estimation_$1.json" \
      > "$out/logs/eval_$1.log" 2>&1
  }
  estimation def 1.3
  estimation nondm 1 & estimation detr3d 1 & wait
  if [ -d runs/clip_weights ]; then
    log "grounding evaluation"
    timeout 120 "${eval_main[@]}" grounding --weights runs/oricorn/weights --clip runs/clip_weights --estimator runs/def/weights \
      --data runs/scenes_test --scenes "${GROUNDING_SCENES:-12}" --no-progress --out "$out/logs/grounding.json" \
      > "$out/logs/grounding.log" 2>&1
  fi
  tar czf "$out/estimator.tgz" runs/def runs/nondm runs/detr3d
else
  echo "unknown stage $stage" >&2; exit 2
fi
log "done"
tar czf "$out/logs.tgz" -C "$out" logs && rm -r "$out/logs"
