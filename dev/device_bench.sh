#!/usr/bin/env bash
# On the GPU machine, after ../shared/device/README.md's calls A and B (PYTHONPATH=$PWD:/tmp/site): the world bench
# of each row below in ONE call (same machine: comparable), 4096 envs, with train-steps/s, JSON and log under $OUT.
#   bash dev/device_bench.sh                       # the rows below
#   ROWS="default|;sleep_off|sim.sleep.enabled=false" bash dev/device_bench.sh
#   EXTRA="policy=assets/policies/rockrl_ppo.pt train_iters=4" bash ...   # appended to every row: the train figure
#                                                                          # of a policy that digs (rockrl.bench)
# ROCKRL_COMMIT names the commit in the JSON (the GPU machine's copy has no usable git history).
set -u
ROWS=${ROWS:-"default|;sleep_off|sim.sleep.enabled=false;fast|sim=fast"}
N=${N:-4096}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/gpu.txt"
IFS=';' read -ra rows <<< "$ROWS"
for row in "${rows[@]}"; do
  name=${row%%|*}; over=${row#*|}
  # DEADLINE (epoch s): a row that would end after it (ROW_S, 120 s each) is skipped, so the call returns its results
  if [ -n "${DEADLINE:-}" ] && [ $(( $(date +%s) + ${ROW_S:-120} )) -gt "$DEADLINE" ]; then
    echo "$name skipped: past DEADLINE" >> "$OUT/gpu.txt"; continue
  fi
  python3 -m rockrl.bench part=world device=cuda:0 "num_envs=[$N]" steps=10 naive=0 train=${TRAIN:-1} profile=1 $over ${EXTRA:-} \
    out="$OUT/bench_$name.json" > "$OUT/bench_$name.log" 2>&1
  echo "$name rc $? ${T0:+at $(( $(date +%s) - T0 )) s}" >> "$OUT/gpu.txt"
done
