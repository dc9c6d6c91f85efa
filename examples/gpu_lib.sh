# Shared by the GPU pipelines (sourced; needs $res and $logs): stage log, the machine's record, the closing
# tarball, the eval CLI and the oracle planning benchmark.
# defcorn-eval by module: the GPU host installs the project without its console scripts.
eval_cli=(python -c 'import sys; from defcorn_agent.cli import eval_main; sys.exit(eval_main())')
log() { echo "[$(date +%T)] $*" >> "$logs/stages.txt"; }
record_device() { nvidia-smi -L > "$logs/device.txt" 2>&1; nproc >> "$logs/device.txt"; }
finish() {  # the logs as results.tgz (written whole or not at all), then the done mark gpu_job.sh waits for
  tar czf "$res/results.tgz.part" -C "$res" logs && mv "$res/results.tgz.part" "$res/results.tgz"
  touch "$res/done"
}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
plan() {  # task (grasp | motion), extra options: 200 scenes with oracle states for PLAN_MINUTES [10]
  local task=$1 name=${1}_${PLAN_TAG:-oracle}; shift  # PLAN_TAG names the result files
  timeout "$(python -c "print(int(60 * ${PLAN_MINUTES:-10} + 120))")" "${eval_cli[@]}" "$task" --scenes 200 \
    --minutes "${PLAN_MINUTES:-10}" --no-progress --out "$logs/$name.json" "$@" > "$logs/$name.log" 2>&1
}
