#!/usr/bin/env bash
# On the offline GPU host (dev/README.md), one GPU: several dev/gpu_scratch.sh runs one after another (each with the GPU
# to itself, so its wall clock is a one-GPU figure) in one process started with setsid, which outlives this script:
# the runs and their evaluations go on between invocations, with no gap for a call to start the next. RUNS holds one
# run per line, "<name> <seed> [override ...]" (as dev/gpu_sweep.sh); run <name> trains in /tmp/runs/<name> and writes
# under $QUEUE_DIR/<name>/ (times.txt, logs, run.tar.gz, once it has ended). Every other variable (TRAIN_S, EVAL,
# EVAL_TO, VAL_IT, ...) reaches each gpu_scratch.sh as it is (DETACH and PRE are not passed: each run trains in the
# queue's process, and the GPU tests or a soak belong before it). Each invocation waits up to WAIT_S s of its own, then
# copies $QUEUE_DIR to $OUT: every run so far, the finished ones with their run.tar.gz.
#   RUNS=$'s2_ent 2 ppo.entropy_coef=3e-4\ns0 0' TRAIN_S=625 EVAL=wall_600s.pt WAIT_S=560 bash dev/gpu_queue.sh
#   WAIT_S=560 bash dev/gpu_queue.sh        # later: wait, collect (RUNS is read once, by the invocation that starts it)
# QUEUE_DIR (default /tmp/queue) holds the queue; a started queue is not started again (remove QUEUE_DIR for a new
# one). SCRATCH names the per-run script (default dev/gpu_scratch.sh beside this one).
set -u
T0=$(date +%s); el() { echo $(( $(date +%s) - T0 )); }
here=$(cd "$(dirname "$0")" && pwd)
SCRATCH=${SCRATCH:-$here/gpu_scratch.sh}
dir=${QUEUE_DIR:-/tmp/queue}
if [ ! -f "$dir/started" ]; then
  source "$here/runs_plan.sh"
  read_runs gpu_queue
  mkdir -p "$dir" && printf '%s\n' "${lines[@]}" > "$dir/started"
  # the queue: each run in turn, each gpu_scratch.sh given its own OUT, SEED, RUN and overrides
  setsid nohup bash -c '
    while read -r name seed extra; do
      mkdir -p "$0/$name"; echo "$name started at $(date +%s)" >> "$0/queue.log"
      env -u DETACH -u PRE OUT="$0/$name" SEED="$seed" RUN="/tmp/runs/$name" TRAIN_EXTRA="$extra" \
        bash "$1" > "$0/$name/queue_run.log" 2>&1
      echo "$name ended (rc $?) at $(date +%s)" >> "$0/queue.log"
    done < "$0/started"; echo "queue done" >> "$0/queue.log"' "$dir" "$SCRATCH" > /dev/null 2>&1 < /dev/null &
  echo $! > "$dir/pid"
  echo "queue started (pid $!, $(nvidia-smi --query-gpu=name --format=csv,noheader 2> /dev/null), commit ${ROCKRL_COMMIT:-?}):" \
    "$(cut -d' ' -f1 "$dir/started" | tr '\n' ' ')" >> "$dir/times.txt"
fi
if [ -f "$dir/pid" ]; then
  pid=$(cat "$dir/pid")
  while kill -0 "$pid" 2> /dev/null && [ "$(el)" -lt "${WAIT_S:-560}" ]; do sleep 5; done
  if kill -0 "$pid" 2> /dev/null; then echo "queue still running after $(el) s of this invocation" >> "$dir/times.txt"
  else rm -f "$dir/pid"; echo "queue ended ($(el) s into this invocation)" >> "$dir/times.txt"; fi
fi
cp -r "$dir"/. "$OUT"/
cat "$dir/times.txt" "$dir/queue.log" 2> /dev/null
