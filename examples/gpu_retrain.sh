#!/usr/bin/env bash
# GPU pipeline that continues oriCORN's pre-training, then trains the estimator on the new weights'
# targets. Run it through examples/gpu_job.sh:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_retrain.sh "$OUT" 560
# Stages (minutes from the environment, defaults in brackets):
#   0. benchmarks/train_throughput.py for oriCORN (pairs/s with online generation and of the train step
#      alone, THROUGHPUT_SECONDS [10] each, 0 = skip), then oriCORN from INIT_ORICORN [assets/oricorn]
#      ("" = random) for ORICORN_MINUTES [10.5], alone on the GPU (but see FREEZE_ENCODER); beside both on the CPUs the estimator's
#      TEST scenes and TRAIN scenes (WORKERS [12]). The new weights then replace assets/oricorn in this copy
#      of the project (the GPU host's), and their held-out accuracy, the collision benchmark and the
#      estimation ceiling are measured.
#      FREEZE_ENCODER=1 trains the decoders alone (defcorn-train oricorn --freeze-encoder): the states, and
#      the shipped estimator, stay valid, and the shipped decoders' oracle grasp benchmark runs beside the
#      training (grasp_oracle_shipped.json: the baseline).
#   1. examples/gpu_estimator.sh from its stage 2: DEF, oracle planning beside it with the new oriCORN
#      (PLAN_MINUTES [10]), the estimation table; its options apply (BASELINES="" trains DEF alone). DEF
#      starts from random weights (the shipped ones learnt the old encoder's targets), or with
#      FREEZE_ENCODER=1 from INIT_WEIGHTS [assets/estimator]. ESTIMATOR=0 stops after stage 0; with
#      FREEZE_ENCODER=1 it runs the oracle planning benchmarks (grasp and motion, 200 scenes) instead.
#      With FREEZE_ENCODER=1, benchmarks/motion_checks.py runs beside stage 1.
# Products (top of runs/results): oricorn.tgz (weights and metrics), then gpu_estimator.sh's.
# A CPU smoke run, in a scratch copy of the project (stage 0 replaces assets/oricorn):
#   INIT_ORICORN= MODEL=small IMAGE_SIZE=16x28 ORICORN_MINUTES=0.5 ... bash examples/gpu_job.sh examples/gpu_retrain.sh out
# (MODEL sizes oriCORN and the estimator; ORICORN_MODEL=default keeps oriCORN the shipped size, which
# FREEZE_ENCODER=1 needs)
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
minutes=${ORICORN_MINUTES:-10.5}
size=${IMAGE_SIZE:-64x112}
init=${INIT_ORICORN-assets/oricorn}
init_options=()
[ -n "$init" ] && init_options=(--init-weights "$init")
freeze=${FREEZE_ENCODER:-0}
oricorn_model=${ORICORN_MODEL:-${MODEL:-default}}
[ "$freeze" = 1 ] && init_options+=(--freeze-encoder)

log "0 oriCORN from ${init:-random weights} ($minutes min); scenes beside"
python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards "${TEST_SHARDS:-4}" --seed 7 \
  --image-size "$size" --workers 2 --no-progress > "$logs/scenes_test.log" 2>&1 &
test_scenes=$!
train_scenes=
estimator=${ESTIMATOR:-1}
if [ "$estimator" = 1 ]; then
  python -m defcorn_env.datagen.cli scenes --out runs/scenes --shards 1000 --image-size "$size" --workers "${WORKERS:-12}" \
    --minutes "$minutes" --no-progress > "$logs/scenes.log" 2>&1 &
  train_scenes=$!
fi
throughput=${THROUGHPUT_SECONDS:-10}
[ "$throughput" != 0 ] && timeout 180 python benchmarks/train_throughput.py --only oricorn --seconds "$throughput" \
  --model "$oricorn_model" --object-chunk 256 --out "$logs/train_throughput.json" > "$logs/train_throughput.log" 2>&1
shipped_grasp=
if [ "$freeze" = 1 ]; then  # the baseline: the shipped decoders' grasps, beside the training, not the throughput run
  PLAN_TAG=oracle_shipped plan grasp &
  shipped_grasp=$!
fi
python -m defcorn_agent.cli oricorn --workdir runs/oricorn "${init_options[@]}" --seed 1 --minutes "$minutes" \
  --model "$oricorn_model" --batch-size "${ORICORN_BATCH:-256}" --object-chunk 256 --eval-every 1000 \
  --eval-pairs 2048 --no-progress > "$logs/oricorn_train.log" 2>&1
python -m defcorn_agent.cli oricorn --workdir runs/oricorn --export runs/oricorn/weights >> "$logs/oricorn_train.log" 2>&1
cp runs/oricorn/metrics.jsonl "$logs/metrics_oricorn.jsonl"
tar czf "$res/oricorn.tgz.part" -C runs/oricorn weights metrics.jsonl && mv "$res/oricorn.tgz.part" "$res/oricorn.tgz"
rm -rf assets/oricorn && cp -r runs/oricorn/weights assets/oricorn  # from here on everything uses the new weights

log "0b new oriCORN: held-out accuracy, collision benchmark, estimation ceiling"
"${eval_cli[@]}" oricorn --pairs 4096 --out "$logs/oricorn_eval.json" > "$logs/oricorn_eval.log" 2>&1 &
oricorn_eval=$!
timeout 240 python benchmarks/collision.py --weights assets/oricorn --pairs 2048 --out "$logs/collision.json" \
  > "$logs/collision.log" 2>&1 &  # it may run on beside the estimator's training
wait "$test_scenes"
"${eval_cli[@]}" estimation --oracle --data runs/scenes_test --max-scenes 256 --minutes 1 \
  --out "$logs/estimation_oracle.json" > "$logs/eval_oracle.log" 2>&1
wait "$oricorn_eval" $train_scenes $shipped_grasp
if [ "$freeze" = 1 ]; then
  timeout 150 python benchmarks/motion_checks.py --seeds 0 6 --strides 1 8 --out "$logs/motion_checks.json" \
    > "$logs/motion_checks.log" 2>&1 &
fi
if [ "$estimator" = 0 ]; then
  if [ "$freeze" = 1 ]; then
    log "1 oracle planning with the new decoders (${PLAN_MINUTES:-10} min)"
    plan grasp &
    plan motion --orion-scenes 3 &
  fi
  wait  # the collision benchmark, the planning
  tar czf "$res/results.tgz.part" -C "$res" logs && mv "$res/results.tgz.part" "$res/results.tgz"
  log "done"; touch "$res/done"; exit 0
fi
[ "$freeze" = 1 ] || export INIT_WEIGHTS=""  # the shipped estimator learnt the old encoder's targets
FROM_STAGE=2 bash examples/gpu_estimator.sh
