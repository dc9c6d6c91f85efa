#!/usr/bin/env bash
# One GPU call: render CLIP training data (TRAIN-split shapes) and held-out data (TEST split) with several
# worker processes, train the grounding CLIP for the rest of MINUTES, evaluate, export.
#   On the device (see README "GPU"): source .gl/activate.sh; bash examples/gpu_clip.sh "$OUT" 8
# Writes under OUT_DIR/clip_run: clip/ (open_clip local-dir folder: open_clip_config.json,
# open_clip_model.safetensors, MODEL_CARD.md; copy it to assets/clip), metrics.jsonl, train.log, summary.json.
set -u
out=${1:?usage: gpu_clip.sh OUT_DIR [MINUTES (all of it, data included)]}
minutes=${2:-8}
run="$out/clip_run"
mkdir -p "$run"
nvidia-smi -L
# python -c, not a heredoc on stdin: spawned data workers re-import the main module from its path
read -r -d '' script <<'PY'
import json, sys, time
start = time.perf_counter()
run, minutes, workers = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
from defcorn_agent.grounding.clip_data import ClipDataConfig, generate_clip_data
from defcorn_agent.grounding.train_clip import ClipTrainConfig, export_clip, train_clip

test = generate_clip_data(ClipDataConfig(split="test"), scenes=320, workers=workers, seed=1)
train = generate_clip_data(ClipDataConfig(), minutes=0.25 * minutes, workers=workers, seed=0)
data_s = time.perf_counter() - start
print(json.dumps({"data_seconds": data_s, "train_scenes": int(train["scenes"]), "train_crops": len(train["crops"]),
                  "train_views": len(train["views"]), "test_crops": len(test["crops"]), "test_views": len(test["views"])}), flush=True)
budget = minutes - data_s / 60 - 0.75  # leave time for the final evaluation and the export
summary = train_clip("runs/clip", budget, None, ClipTrainConfig(batch_size=512, view_batch=64, log_every=100, eval_every=2000),
                     data=train, eval_data=test, progress=False)
summary.update(data_seconds=data_s, train_scenes=int(train["scenes"]), total_seconds=time.perf_counter() - start)
export_clip("runs/clip", f"{run}/clip")
json.dump(summary, open(f"{run}/summary.json", "w"), indent=2)
print(json.dumps(summary), flush=True)
PY
python -c "$script" "$run" "$minutes" "${CLIP_WORKERS:-$(( $(nproc) - 1 ))}" > "$run/train.log" 2>&1
tail -c 3000 "$run/train.log"
cp runs/clip/metrics.jsonl "$run/"
ls -la "$run" "$run/clip"
