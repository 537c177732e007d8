#!/usr/bin/env bash
# On the offline GPU host (dev/README.md), after the stack is installed (PYTHONPATH=$PWD:/tmp/site): the long soaks of
# BENCHMARKS.md ("Soak"), `python -m rockrl.bench part=soak` with DRIVERS (in that order) and ENV_STEPS env steps per
# driver at NUM_ENVS envs, as one process in its own process session (setsid), which outlives this script: a soak
# longer than one invocation's time limit goes on, and a later invocation waits for it. Each invocation waits up to
# WAIT_S s of its own, then copies what there is to $OUT: soak.json (rewritten after each driver, so a soak cut short
# keeps the drivers it finished), soak.log, times.txt.
#   DRIVERS="bang_bang policy uniform" ENV_STEPS=10000000 WAIT_S=560 bash dev/gpu_soak.sh   # start it, then wait
#   WAIT_S=560 bash dev/gpu_soak.sh                                                          # later: wait, collect
# SOAK_DIR (default /tmp/soak) holds the run; a finished soak is not started again (remove SOAK_DIR for a new one).
set -u
T0=$(date +%s); el() { echo $(( $(date +%s) - T0 )); }
dir=${SOAK_DIR:-/tmp/soak}
mkdir -p "$dir"
if [ ! -f "$dir/started" ]; then
  drivers=$(echo ${DRIVERS:-bang_bang policy uniform} | tr ' ' ',')
  [[ $drivers =~ ^[a-z_,]+$ ]] || { echo "gpu_soak: bad DRIVERS '${DRIVERS:-}'"; exit 2; }
  cmd=(python3 -m rockrl.bench part=soak device=cuda:0 num_envs=${NUM_ENVS:-4096} "drivers=[$drivers]"
       env_steps=${ENV_STEPS:-10000000} out=$dir/soak.json)
  echo "${cmd[*]}" > "$dir/started"
  setsid nohup "${cmd[@]}" > "$dir/soak.log" 2>&1 < /dev/null &
  echo $! > "$dir/pid"
  echo "soak started (pid $!, $(nvidia-smi --query-gpu=name --format=csv,noheader), commit ${ROCKRL_COMMIT:-?}): ${cmd[*]}" \
    >> "$dir/times.txt"
fi
if [ -f "$dir/pid" ]; then
  pid=$(cat "$dir/pid")
  while kill -0 "$pid" 2> /dev/null && [ "$(el)" -lt "${WAIT_S:-560}" ]; do sleep 5; done
  if kill -0 "$pid" 2> /dev/null; then echo "soak still running after $(el) s of this invocation" >> "$dir/times.txt"
  else rm -f "$dir/pid"; echo "soak ended ($(el) s into this invocation)" >> "$dir/times.txt"; fi
fi
cp "$dir"/soak.json "$dir"/soak.log "$dir"/times.txt "$OUT"/ 2> /dev/null
cat "$dir/times.txt"; tail -3 "$dir/soak.log"
