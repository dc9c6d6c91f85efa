#!/usr/bin/env bash
# Runs a pipeline script on the GPU machine as a detached job that outlives one device call.
#   source .gl/activate.sh; bash examples/gpu_job.sh PIPELINE.sh OUT_DIR [WAIT_SECONDS]
# The first call starts PIPELINE.sh (or finds it running); every call waits up to WAIT_SECONDS (560)
# for it to finish, then copies the files the pipeline left at the top of runs/results (its
# products: it writes each one there only when it is complete) and a tarball of its logs to OUT_DIR.
# Call again while the machine is still warm to wait for the rest. The pipeline writes its logs to
# runs/results/logs and touches runs/results/done at the end.
set -u
pipeline=${1:?usage: gpu_job.sh PIPELINE.sh OUT_DIR [WAIT_SECONDS]}
out=${2:?usage: gpu_job.sh PIPELINE.sh OUT_DIR [WAIT_SECONDS]}
wait_s=${3:-560}
export res=runs/results
mkdir -p "$res/logs"
if [ ! -f "$res/pid" ] || ! kill -0 "$(cat "$res/pid")" 2>/dev/null; then
  [ -f "$res/done" ] || { setsid bash "$pipeline" > "$res/logs/pipeline.log" 2>&1 & echo $! > "$res/pid"; }
fi
for _ in $(seq "$wait_s"); do  # until done, or the pipeline died
  { [ -f "$res/done" ] || ! kill -0 "$(cat "$res/pid")" 2>/dev/null; } && break; sleep 1
done
tail -n 25 "$res/logs/stages.txt"
find "$res" -maxdepth 1 -type f ! -name pid ! -name done -exec cp {} "$out/" \;
tar czf "$out/logs.tgz" -C "$res" logs
