#!/usr/bin/env bash
# GPU pipeline for perception from the images with the shipped weights (assets/): the estimation table on
# GPU_SCENES [128] TEST scenes (the hull from the segmentation net, its ceiling with the true masks, DEF,
# hull+def), then together, each for BENCH_MINUTES [12]: language pick-and-place with oracle and with
# estimated states on the same seeds (0-15, 100-115: the seeds earlier runs were read on; 200-231: new),
# oracle on the shelf (seeds 0-31), Grasp-v0 and MotionPlan-v0 with both. Run it through examples/gpu_job.sh:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_perception.sh "$OUT" 560
# Products (top of runs/results): results.tgz (every JSON, Markdown table and log).
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
record_device
minutes=${BENCH_MINUTES:-12}
limit=$(python -c "print(int(60 * $minutes + 300))")

log "1 TEST scenes and the estimation table"
data=runs/scenes_test_final
[ -f "$data/manifest.json" ] || python -m defcorn_env.datagen.cli scenes --out "$data" --shards 2 --shard-size 64 \
  --split test --seed 9000 --workers 14 --no-progress > "$logs/scenes_test128.log" 2>&1
estimation() {  # name, options...
  local name=$1; shift
  "${eval_cli[@]}" estimation --data "$data" --max-scenes "${GPU_SCENES:-128}" --no-progress --out "$logs/$name.json" \
    --table "$logs/$name.md" "$@" > "$logs/$name.log" 2>&1
}
estimation estimation_hull --method hull

log "2 pick-and-place and grasp, oracle and from the images (${minutes} min each, together)"
bench() {  # name, command...
  local name=$1; shift
  timeout "$limit" "${eval_cli[@]}" "$@" --minutes "$minutes" --no-progress --out "$logs/$name.json" \
    --table "$logs/$name.md" > "$logs/$name.log" 2>&1
}
for seed in 0 100 200; do
  episodes=16; [ "$seed" = 200 ] && episodes=32
  bench "pickplace_oracle_$seed" pickplace --oracle --seed "$seed" --episodes "$episodes" --workers 2 &
  bench "pickplace_hull_$seed" pickplace --perception hull --seed "$seed" --episodes "$episodes" --workers 2 &
done
bench pickplace_oracle_shelf_0 pickplace --oracle --scene shelf --seed 0 --episodes 32 --workers 2 &
bench grasp_hull grasp --scenes 200 --perception hull &
bench motion_hull motion --scenes 200 --perception hull --orion-scenes 0 &
{ estimation estimation_hull_true_masks --method hull --true-masks
  estimation estimation_def --method def --samples 32
  estimation estimation_hull_def --method hull+def --samples 4
  estimation estimation_ceiling --oracle; } &
wait
log "done"
finish
