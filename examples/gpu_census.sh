#!/usr/bin/env bash
# Pick-and-place failure census with oracle states on the GPU machine's CPU cores (the planner runs on the
# CPU here: JAX_PLATFORMS=cpu, so that it leaves the GPU to a training pipeline beside it): CENSUS_EPISODES
# [64] episodes from seed CENSUS_SEED [200] on the table and on the shelf, in CENSUS_PROCS [4] processes per
# scene, each pinned to 2 cores from core CENSUS_FIRST_CORE [2] on (cycling over the machine's cores), each
# for at most CENSUS_MINUTES [7]; then
# benchmarks/pickplace_census.py over all of them. Run it through examples/gpu_job.sh, or beside another
# pipeline (examples/gpu_continue_census.sh):
#   source .gl/activate.sh; bash examples/gpu_job.sh examples/gpu_census.sh "$OUT" 560
# Products (top of runs/results): census.tgz (the JSONs and census.md).
set -u
res=${res:-runs/results}
logs=$res/logs
mkdir -p "$logs/census"
source examples/gpu_lib.sh
episodes=${CENSUS_EPISODES:-64}; seed=${CENSUS_SEED:-200}; procs=${CENSUS_PROCS:-4}
minutes=${CENSUS_MINUTES:-7}; core=${CENSUS_FIRST_CORE:-2}; cores=$(nproc)
per=$(( (episodes + procs - 1) / procs ))
log "census: $episodes oracle episodes per scene from seed $seed, $procs processes per scene"
for scene in table shelf; do
  for p in $(seq 0 $((procs - 1))); do
    first=$((seed + p * per))
    pin="$((core % cores)),$(((core + 1) % cores))"; core=$((core + 2))
    JAX_PLATFORMS=cpu OMP_NUM_THREADS=2 timeout $((60 * minutes + 240)) taskset -c "$pin" \
      "${eval_cli[@]}" pickplace --oracle --scene "$scene" \
      --seed "$first" --episodes "$per" --minutes "$minutes" --no-progress \
      --out "$logs/census/${scene}_$first.json" > "$logs/census/${scene}_$first.log" 2>&1 &
  done
done
wait
python benchmarks/pickplace_census.py "$logs"/census/*.json --out "$logs/census/census.md" > /dev/null 2>&1
log "census done: $(head -1 "$logs/census/census.md" 2>/dev/null)"
tar czf "$res/census.tgz.part" -C "$logs" census && mv "$res/census.tgz.part" "$res/census.tgz"
[ "${CENSUS_BESIDE:-0}" = 1 ] || touch "$res/done"  # alone (not beside another pipeline): the job's end
