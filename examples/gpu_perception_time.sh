#!/usr/bin/env bash
# GPU timing of the default perception (hull + shape fit) with its stage table: GPU_SCENES [16] TEST scenes
# generated here, benchmarks/perception_time.py on them (the shape fit against no fit, same run). Run it
# through examples/gpu_job.sh:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_perception_time.sh "$OUT" 540
# Products (top of runs/results): perception_time.json, results.tgz (the logs).
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
record_device
log "1 TEST scenes"
data=runs/scenes_test_time
[ -f "$data/manifest.json" ] || python -m defcorn_env.datagen.cli scenes --out "$data" --shards 1 \
  --shard-size "${GPU_SCENES:-16}" --split test --seed 9000 --workers 14 --no-progress > "$logs/scenes.log" 2>&1
log "2 perception time"
python benchmarks/perception_time.py --data "$data" --scenes "${GPU_SCENES:-16}" --repeats 2 \
  > "$logs/perception_time.json" 2> "$logs/perception_time.log" && cp "$logs/perception_time.json" "$res/"
log "done"
finish
