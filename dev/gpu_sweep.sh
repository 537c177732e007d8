#!/usr/bin/env bash
# On the offline GPU host (dev/README.md): several dev/gpu_scratch.sh runs at once, one per GPU of a multi-GPU machine
# (CUDA_VISIBLE_DEVICES=i for the i-th run: each run has a GPU to itself, so its wall clock is a one-GPU figure), e.g.
# the seeds of a recipe and its ablations in one go. RUNS holds one run per line, "<name> <seed> [override ...]"
# (blank lines and lines starting with # skipped); run i writes under $OUT/<name>/ (times.txt, logs, run.tar.gz) and
# trains in /tmp/runs/<name>. Every other variable (DETACH, TRAIN_S, WAIT_S, EVAL, EVAL_ACTIONS, VAL_IT, ...) reaches each
# gpu_scratch.sh as it is; PRE (the GPU tests, a soak) runs with the first run only.
#   RUNS=$'s0 0\ns1 1\ns2 2\nno_bounds 0 ppo.bounds_loss_coef=0' DETACH=1 TRAIN_S=1290 WAIT_S=560 bash dev/gpu_sweep.sh
#   RUNS=... WAIT_S=560 bash dev/gpu_sweep.sh                                  # later: wait for the runs
#   RUNS=... WAIT_S=300 EVAL="wall_600s.pt wall_1200s.pt" bash dev/gpu_sweep.sh   # then evaluate each on its GPU
# More runs than GPUs is refused (exit 2) before anything starts. SCRATCH names the per-run script (default
# dev/gpu_scratch.sh beside this one).
set -u
here=$(cd "$(dirname "$0")" && pwd)
SCRATCH=${SCRATCH:-$here/gpu_scratch.sh}
source "$here/runs_plan.sh"
read_runs gpu_sweep
gpus=$(nvidia-smi -L 2> /dev/null | grep -c '^GPU ')
[ ${#lines[@]} -le "$gpus" ] || { echo "gpu_sweep: ${#lines[@]} runs for $gpus GPUs (one run per GPU)"; exit 2; }
pre=${PRE:-}
for i in "${!lines[@]}"; do
  read -r name seed extra <<< "${lines[$i]}"
  mkdir -p "$OUT/$name"
  [ "$i" -eq 0 ] && p=$pre || p=
  CUDA_VISIBLE_DEVICES=$i OUT=$OUT/$name SEED=$seed RUN=/tmp/runs/$name PRE=$p TRAIN_EXTRA="${extra:-}" \
    bash "$SCRATCH" > "$OUT/$name/sweep.log" 2>&1 &
done
wait
for line in "${lines[@]}"; do
  read -r name _ <<< "$line"
  echo "== $name (GPU run $line)"; cat "$OUT/$name/times.txt" 2> /dev/null
done
