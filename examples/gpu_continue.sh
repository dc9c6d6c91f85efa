#!/usr/bin/env bash
# GPU pipeline that continues oriCORN's decoders, f_enc frozen, on the thin-wall occupancy queries
# (PairConfig.occ_inside_fraction, the training default), so that the states z, the shipped estimator,
# the segmentation-based perception and the grounding stay valid. Run it through examples/gpu_job.sh:
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_continue.sh "$OUT" 540
# Stages (settings from the environment, defaults in brackets):
#   a. the baseline, beside the training: benchmarks/thin_walls.py on INIT_ORICORN [assets/oricorn]
#      (THIN_SHAPES per category [all 16], THIN_QUERIES [1024] of each set per shape) and, with
#      BASELINE_EVAL [1], its held-out accuracy (defcorn-eval oricorn --pairs EVAL_PAIRS [4096]).
#   b. defcorn-train oricorn --init-weights INIT_ORICORN --freeze-encoder for ORICORN_MINUTES [7], batch
#      ORICORN_BATCH [256], --object-chunk OBJECT_CHUNK [256] ("" = the generator's default), seed SEED [1],
#      the learning rate of the shipped run (the model config's 4e-4) after a linear warmup of WARMUP_STEPS
#      [100; 0 where INIT_ORICORN holds an optimiser state, which is then resumed]: a fresh Adam's first
#      steps are a full learning rate in every parameter (in a CPU smoke run one such step, of 4 pairs,
#      made the shipped f_occ call every thin-walls query inside: accuracy 0.81 -> 0.47);
#      TRAIN_EVAL_PAIRS [0] held-out pairs inside the run (stage d measures the weights);
#      ORICORN_SHAPES caps the library (smoke runs).
#   c. the export: weights with the optimiser state (optimizer/) and training_log.json (cumulative steps,
#      pairs and GPU minutes, continuing INIT_ORICORN's log), plus the run's metrics.jsonl.
#   d. the new weights: held-out accuracy (defcorn-eval oricorn --pairs EVAL_PAIRS, the query mix of the
#      reference accuracies) and benchmarks/thin_walls.py, side by side.
#   e. products at the top of runs/results: oricorn_continue.tgz (the weights folder; at most 15 MB, else
#      without optimizer/), thin_walls_{shipped,new}.{json,md}, oricorn_eval_{shipped,new}.json,
#      training_log.json, and results.tgz (every log and JSON).
# About 8.5 minutes of wall time on one H100 with the defaults (7 minutes of training, the compile included).
# A CPU smoke run, in a scratch copy of the project (PYTHONPATH: the copy's code):
#   ORICORN_MINUTES=0.3 ORICORN_BATCH=4 OBJECT_CHUNK= ORICORN_SHAPES=1 EVAL_PAIRS=8 THIN_SHAPES=1 THIN_QUERIES=128 \
#     bash examples/gpu_job.sh examples/gpu_continue.sh out 600
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs"
source examples/gpu_lib.sh
nvidia-smi -L > "$logs/device.txt" 2>&1 || echo "no nvidia-smi" > "$logs/device.txt"
began=$(date +%s)
init=${INIT_ORICORN:-assets/oricorn}
minutes=${ORICORN_MINUTES:-7}
eval_pairs=${EVAL_PAIRS:-4096}
work=runs/oricorn_continue
weights=$work/weights
library=()
[ -n "${ORICORN_SHAPES:-}" ] && library=(--shapes-per-category "$ORICORN_SHAPES")
warmup=${WARMUP_STEPS:-$([ -d "$init/optimizer" ] && echo 0 || echo 100)}
chunk=()
[ -n "${OBJECT_CHUNK-256}" ] && chunk=(--object-chunk "${OBJECT_CHUNK-256}")

thin() {  # weights folder, name: f_occ's recall inside thin parts, per category
  timeout 400 python benchmarks/thin_walls.py --weights "$1" ${THIN_SHAPES:+--shapes "$THIN_SHAPES"} \
    --queries "${THIN_QUERIES:-1024}" --out "$logs/thin_walls_$2.json" --table "$logs/thin_walls_$2.md" \
    > "$logs/thin_walls_$2.log" 2>&1
}
held_out() {  # weights folder, name: the decoders' accuracy on held-out TEST-split pairs
  timeout 400 "${eval_cli[@]}" oricorn --weights "$1" --pairs "$eval_pairs" "${library[@]}" \
    --out "$logs/oricorn_eval_$2.json" > "$logs/oricorn_eval_$2.log" 2>&1
}
product() {  # file under $logs, name at the top of $res (written whole: a .part renamed)
  [ -f "$1" ] && cp "$1" "$res/$2.part" && mv "$res/$2.part" "$res/$2"
}

log "a baseline of $init: thin walls$([ "${BASELINE_EVAL:-1}" = 1 ] && echo ", held-out accuracy"), beside the training"
thin "$init" shipped &
[ "${BASELINE_EVAL:-1}" = 1 ] && held_out "$init" shipped &

log "b decoders from $init, encoder frozen, thin-wall queries: $minutes min, batch ${ORICORN_BATCH:-256}, warmup $warmup"
rm -rf "$work"  # a work folder left by an earlier job would be resumed instead
timeout "$(python -c "print(int(60 * $minutes + 240))")" python -m defcorn_agent.cli oricorn --workdir "$work" \
  --init-weights "$init" --freeze-encoder --seed "${SEED:-1}" --minutes "$minutes" \
  --batch-size "${ORICORN_BATCH:-256}" --warmup-steps "$warmup" "${chunk[@]}" "${library[@]}" \
  --eval-every 1000 --eval-pairs "${TRAIN_EVAL_PAIRS:-0}" --no-progress > "$logs/oricorn_train.log" 2>&1
log "b done (exit $?): $(grep -o '"\(steps_this_run\|pairs_per_s\|first_step_s\)": [0-9.]*' "$logs/oricorn_train.log" | tr '\n' ' ')"

log "c export with the optimiser state and the training log"
python -m defcorn_agent.cli oricorn --workdir "$work" --export "$weights" > "$logs/oricorn_export.log" 2>&1
cp "$work/metrics.jsonl" "$weights/metrics.jsonl" 2>/dev/null
cp "$work/metrics.jsonl" "$logs/metrics_oricorn.jsonl" 2>/dev/null
cp "$weights/training_log.json" "$logs/training_log.json" 2>/dev/null

log "d new weights: held-out accuracy and thin walls"
held_out "$weights" new &
thin "$weights" new &
wait  # stage d and the baseline

log "e products"
for name in thin_walls_shipped.json thin_walls_shipped.md thin_walls_new.json thin_walls_new.md \
            oricorn_eval_shipped.json oricorn_eval_new.json training_log.json; do
  product "$logs/$name" "$name"
done
if [ -f "$weights/meta.json" ]; then
  tar czf "$res/oricorn_continue.tgz.part" -C "$work" weights
  if [ "$(stat -c %s "$res/oricorn_continue.tgz.part")" -gt 15000000 ]; then
    log "e weights tarball over 15 MB: packed without optimizer/"
    tar czf "$res/oricorn_continue.tgz.part" -C "$work" --exclude weights/optimizer weights
  fi
  mv "$res/oricorn_continue.tgz.part" "$res/oricorn_continue.tgz"
  du -sb "$weights" "$res/oricorn_continue.tgz" >> "$logs/stages.txt"
fi
log "done in $(( $(date +%s) - began )) s"
finish
