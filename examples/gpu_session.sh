#!/usr/bin/env bash
# Both GPU pipelines in one machine session: examples/gpu_estimator.sh, then examples/gpu_agent.sh with
# the DEF weights just trained in place of assets/estimator (on the GPU host's copy only). Run it
# through examples/gpu_job.sh; the environment options of both scripts apply. Products (top of
# runs/results): the estimator's estimators.tgz, def_checkpoint.tgz, results.tgz, and agent_results.tgz.
set -u
top=${res:-runs/results}
mkdir -p "$top/logs"
log() { echo "[$(date +%T)] $*" >> "$top/logs/stages.txt"; }
log "estimator pipeline"
res=$top/estimator bash examples/gpu_estimator.sh
cp "$top"/estimator/*.tgz "$top/"
if [ -f runs/def/weights/meta.json ]; then
  log "agent pipeline with the new DEF weights"
  rm -rf assets/estimator && cp -r runs/def/weights assets/estimator
  res=$top/agent bash examples/gpu_agent.sh
  cp "$top/agent/results.tgz" "$top/agent_results.tgz"
fi
log "done"
touch "$top/done"
