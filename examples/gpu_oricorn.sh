#!/usr/bin/env bash
# One GPU call: dataset throughput (issue figures), then oriCORN pre-training resumed from runs/oricorn.
#   On the device (see README "GPU"): source .gl/activate.sh; bash examples/gpu_oricorn.sh "$OUT" 6
# Writes datagen.json / collision.json / train.log and the updated runs/oricorn under the output folder;
# carry runs/oricorn back on the next call to resume.
set -u
out=${1:?usage: gpu_oricorn.sh OUT_DIR [TRAIN_MINUTES]}
minutes=${2:-6}
export XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi -L
if [ ! -f "$out/datagen.json" ]; then
  timeout 240 python benchmarks/datagen.py --minutes 0.4 --pair-batch 1024 --object-chunk 256 --query-chunk 128 \
    --workers "$(( $(nproc) - 1 ))" --out /tmp/datagen > "$out/datagen.log" 2>&1
  cp /tmp/datagen/results.json "$out/datagen.json"
fi
mkdir -p runs/oricorn
python -m defcorn_agent.cli oricorn --workdir runs/oricorn --minutes "$minutes" --batch-size 256 --object-chunk 256 \
  --eval-every 1000 --eval-pairs 2048 --no-progress > "$out/train.log" 2>&1
tail -c 3000 "$out/train.log"
python -m defcorn_agent.cli oricorn --workdir runs/oricorn --export runs/oricorn/weights
python benchmarks/collision.py --weights runs/oricorn/weights --pairs 4096 --out "$out/collision.json" > /dev/null 2>&1
cp -r runs/oricorn "$out/"
