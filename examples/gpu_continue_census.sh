#!/usr/bin/env bash
# examples/gpu_continue.sh (oriCORN's decoders continued on the GPU) and, beside it on the CPU cores,
# examples/gpu_census.sh (the oracle pick-and-place census), each in a results folder of its own; their
# products are copied to the top of runs/results as each finishes. Run it through examples/gpu_job.sh:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_continue_census.sh "$OUT" 560
# Settings: those of both scripts (ORICORN_MINUTES, CENSUS_EPISODES, CENSUS_MINUTES, ...).
set -u
res=${res:-runs/results}
mkdir -p "$res/logs"
lift() {  # results folder: copy its products (plain files at its top) to the top of $res
  find "$1" -maxdepth 1 -type f ! -name pid ! -name done -exec cp {} "$res/" \;
}
( res=$res/continue bash examples/gpu_continue.sh > "$res/logs/continue.log" 2>&1; lift "$res/continue" ) &
( res=$res/census CENSUS_BESIDE=1 bash examples/gpu_census.sh > "$res/logs/census.log" 2>&1; lift "$res/census" ) &
wait
cat "$res"/continue/logs/stages.txt "$res"/census/logs/stages.txt > "$res/logs/stages.txt" 2>/dev/null
touch "$res/done"
