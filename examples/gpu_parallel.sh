#!/usr/bin/env bash
# Data-parallel training measured on the GPUs of one host (issue: two GPUs of one host), one command:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_parallel.sh "$OUT" 560
# on a machine with 2 GPUs (nvidia-h100-x2 or nvidia-h200-x2). In turn:
# 1. benchmarks/train_throughput.py on 1 and on 2 GPUs at the same per-device batch: oriCORN pairs/s and
#    DEF scenes/s (THROUGHPUT_SECONDS [60] per row);
# 2. oriCORN pre-training from the same seed for PARALLEL_STEPS [300] steps of the same global batch on 1 GPU,
#    on 2 GPUs of one process, and on 2 processes of one GPU each joined by jax.distributed (the multi-host
#    path): their losses after the same samples;
# 3. parallel_summary.json: the scaling ratios and the three losses side by side.
# DEFCORN_FORCE_CPU_DEVICES=2 runs the same on 2 forced CPU devices (the smoke test on a CPU machine).
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
record_device
seconds=${THROUGHPUT_SECONDS:-60}
steps=${PARALLEL_STEPS:-300}
model=${PARALLEL_MODEL:-default}
batch=${PARALLEL_BATCH:-512}
chunk=${PARALLEL_CHUNK:-256}
train=(python -c 'import sys; from defcorn_agent.cli import train_main; sys.exit(train_main())')
if [ -n "${DEFCORN_FORCE_CPU_DEVICES:-}" ]; then
  export JAX_PLATFORMS=cpu
  two=(env XLA_FLAGS="--xla_force_host_platform_device_count=$DEFCORN_FORCE_CPU_DEVICES")
  first=(env) second=(env)
else
  two=(env CUDA_VISIBLE_DEVICES=0,1)
  first=(env CUDA_VISIBLE_DEVICES=0) second=(env CUDA_VISIBLE_DEVICES=1)
fi

log "1 throughput on 1 and 2 devices"
for n in 1 2; do
  "${two[@]}" python benchmarks/train_throughput.py --model "$model" --devices "$n" --seconds "$seconds" \
    --object-chunk "$chunk" --out "$logs/throughput_${n}.json" > "$logs/throughput_${n}.log" 2>&1
done

log "2 the same training on 1 device, 2 devices and 2 processes"
common=(oricorn --model "$model" --steps "$steps" --batch-size "$batch" --object-chunk "$chunk" --seed 0
        --log-every 10 --no-progress)
"${first[@]}" "${train[@]}" "${common[@]}" --workdir "$res/run_1" > "$logs/train_1.log" 2>&1
"${two[@]}" "${train[@]}" "${common[@]}" --workdir "$res/run_2" > "$logs/train_2.log" 2>&1
port=$((20000 + RANDOM % 20000))
for rank in 0 1; do
  runner=("${first[@]}"); [ "$rank" = 1 ] && runner=("${second[@]}")
  "${runner[@]}" "${train[@]}" "${common[@]}" --workdir "$res/run_2p" --coordinator "127.0.0.1:$port" \
    --num-processes 2 --process-id "$rank" > "$logs/train_2p_$rank.log" 2>&1 &
done
wait

log "3 summary"
python - "$res" "$logs" <<'PY' > "$logs/parallel_summary.log" 2>&1
import json, sys
from pathlib import Path
res, logs = Path(sys.argv[1]), Path(sys.argv[2])
out = {}
one, two = (json.loads((logs / f"throughput_{n}.json").read_text()) for n in (1, 2))
out["device"] = one["device"]
out["oricorn_pairs_per_s"] = {"1": one["oricorn"]["pairs_per_s"], "2": two["oricorn"]["pairs_per_s"]}
out["estimator_scenes_per_s"] = {"1": one["estimator"]["scenes_per_s"], "2": two["estimator"]["scenes_per_s"]}
out["scaling"] = {k: v["2"] / v["1"] for k, v in (("oricorn", out["oricorn_pairs_per_s"]),
                                                  ("estimator", out["estimator_scenes_per_s"]))}
def last(run):
    rows = [json.loads(l) for l in (res / run / "metrics.jsonl").read_text().splitlines() if l.strip()]
    rows = [r for r in rows if "loss" in r]
    return {"step": rows[-1]["step"], "loss": rows[-1]["loss"]}
out["loss_after_the_same_samples"] = {run: last(run) for run in ("run_1", "run_2", "run_2p")}
text = json.dumps(out, indent=1)
print(text)
(res / "parallel_summary.json").write_text(text)
PY
log "done"
cp "$logs"/throughput_*.json "$res/" 2>/dev/null
finish
