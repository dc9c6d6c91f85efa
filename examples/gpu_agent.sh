#!/usr/bin/env bash
# GPU pipeline for the agent's tables with the shipped weights (assets/): per-stage times, then the
# language pick-and-place, grasp and motion benchmarks with oracle and with estimated states, and
# grounding among estimates. Run it through examples/gpu_job.sh (see README "GPU"):
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_agent.sh "$OUT" 560
# Stages (minutes from the environment, defaults in brackets):
#   1. benchmarks/pipeline.py, alone on the GPU: PIPELINE_SCENES [6] table scenes with the estimator and
#      DEF-oriON beside, and (PIPELINE_ORACLE [1]) the same with oracle states
#   2. together, each for BENCH_MINUTES [5]: defcorn-eval pickplace (oracle and from the images, ENV_WORKERS [4]
#      envs each), grasp and motion (oracle + estimated states), grounding among estimates
# Products (top of runs/results): results.tgz (every JSON, Markdown table and log).
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
nvidia-smi -L > "$logs/device.txt" 2>&1
minutes=${BENCH_MINUTES:-5}
limit=$(python -c "print(int(60 * $minutes + 300))")  # the budget, compilation and the last episode

log "1 per-stage times (${PIPELINE_SCENES:-6} scenes)"
python benchmarks/pipeline.py --estimator assets/estimator --orion --scenes "${PIPELINE_SCENES:-6}" \
  --out "$logs/pipeline_gpu_estimator" > "$logs/pipeline_estimator.log" 2>&1
[ "${PIPELINE_ORACLE:-1}" = 1 ] && python benchmarks/pipeline.py --oracle --orion --scenes "${PIPELINE_SCENES:-6}" \
  --out "$logs/pipeline_gpu_oracle" > "$logs/pipeline_oracle.log" 2>&1

log "2 pick-and-place, grasp, motion, grounding (${minutes} min each, together)"
bench() {  # name, command...
  local name=$1; shift
  timeout "$limit" "${eval_cli[@]}" "$@" --minutes "$minutes" --no-progress --out "$logs/$name.json" \
    --table "$logs/$name.md" > "$logs/$name.log" 2>&1
}
bench pickplace_oracle pickplace --oracle --episodes 200 --workers "${ENV_WORKERS:-4}" &
bench pickplace_estimator pickplace --episodes 200 --workers "${ENV_WORKERS:-4}" &
bench grasp grasp --scenes 200 --perception hull &
bench motion motion --scenes 200 --perception hull --orion-scenes 2 &
{ [ -f runs/scenes_test/manifest.json ] || python -m defcorn_env.datagen.cli scenes --out runs/scenes_test --split test --shards 1 --seed 7 --workers 2 \
    --no-progress > "$logs/scenes_test.log" 2>&1
  timeout "$limit" "${eval_cli[@]}" grounding --data runs/scenes_test --scenes 30 --timing-scenes 3 \
  --estimator assets/estimator --no-progress --out "$logs/grounding_est.json" > "$logs/grounding_est.log" 2>&1; } &
wait
log "done"
finish
