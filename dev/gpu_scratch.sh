#!/usr/bin/env bash
# On the offline GPU host (dev/README.md): PPO from scratch (ppo=scratch), one seed, for TRAIN_S seconds of this invocation,
# stopped by SIGINT (atomic last.pt); a second invocation with the same RUN resumes it (wall_s in metrics.csv adds up).
# Before the training, optionally (PRE="tests soak") the GPU tests of TESTS and a short soak of SOAK_STEPS env steps per
# driver. After it, EVAL="ck1 ck2 ..." (paths under the run's checkpoints/) are evaluated on EVAL_EPISODES fresh episodes
# per scenario of EVAL_SCENARIO. Results under $OUT: times.txt, the run (metrics, config, checkpoints) as run.tar.gz,
# logs, the soak and eval JSON.
#   PRE="tests soak" TRAIN_S=300 bash dev/gpu_scratch.sh            # first invocation (after the stack is installed)
#   TRAIN_S=480 EVAL="wall_600s.pt last.pt" bash dev/gpu_scratch.sh  # a later invocation: resume, then evaluate
# DETACH=1 starts the training in its own process session (setsid), which outlives the script: later invocations
# (TRAIN_S unset) wait for it up to WAIT_S s of their own, so a run longer than one invocation's time limit needs no
# resume (no burn-in, no reset of every env). EVAL runs once the training has ended. An EVAL entry with a
# slash is a checkpoint path of any run; EVAL_ACTIONS="mean sample" evaluates each checkpoint with each policy_action.
#   PRE=tests DETACH=1 TRAIN_S=1290 bash dev/gpu_scratch.sh   # then: WAIT_S=570 bash dev/gpu_scratch.sh, ... EVAL=...
set -u
T0=$(date +%s); el() { echo $(( $(date +%s) - T0 )); }
SEED=${SEED:-0}; RUN=${RUN:-$PWD/outputs/scratch_seed$SEED}
if [ -f .device/c/kcache.tar.xz ] && [ -z "${WARP_CACHE_PATH:-}" ]; then
  mkdir -p /tmp/kcache && tar xJf .device/c/kcache.tar.xz -C /tmp/kcache && export WARP_CACHE_PATH=/tmp/kcache
fi
echo "start $(nvidia-smi --query-gpu=name --format=csv,noheader) commit ${ROCKRL_COMMIT:-?}" >> $OUT/times.txt
for step in ${PRE:-}; do case $step in
  tests)
    timeout ${TESTS_S:-150} python3 -m pytest -q -n 0 -m gpu -p no:cacheprovider ${TESTS:-tests/test_faults.py tests/test_dem.py} \
      > $OUT/pytest_gpu.log 2>&1; echo "gpu tests rc $? at $(el) s: $(tail -1 $OUT/pytest_gpu.log)" >> $OUT/times.txt ;;
  soak)
    timeout ${SOAK_TO:-240} python3 -m rockrl.bench part=soak device=cuda:0 num_envs=${SOAK_ENVS:-4096} env_steps=${SOAK_STEPS:-250000} \
      out=$OUT/soak.json > $OUT/soak.log 2>&1; echo "soak rc $? at $(el) s" >> $OUT/times.txt ;;
esac; done
mkdir -p $(dirname $RUN)
if [ "${TRAIN_S:-0}" -gt 0 ]; then
  if [ -f $RUN/checkpoints/last.pt ]; then args="resume=$RUN"; else args="ppo=scratch seed=$SEED"; fi
  train=(timeout -s INT ${TRAIN_S} python3 -m rockrl.train $args device=cuda:0 logger.progress_bar=false logger.plots=false
    logger.validate_interval=${VAL_IT:-40} logger.validate_envs=256 logger.validate_episodes=256
    'logger.checkpoint_wall_s=[300,600,900,1200]' ${TRAIN_EXTRA:-} hydra.run.dir=$RUN)
  if [ "${DETACH:-0}" = 1 ]; then
    setsid nohup "${train[@]}" >> $RUN.train.log 2>&1 < /dev/null &
    echo $! > $RUN.pid; echo "train detached (pid $!) at $(el) s" >> $OUT/times.txt
  else
    "${train[@]}" >> $RUN.train.log 2>&1
    echo "train rc $? at $(el) s" >> $OUT/times.txt
  fi
fi
if [ -f $RUN.pid ]; then  # a detached training, of this invocation or an earlier one
  pid=$(cat $RUN.pid)
  while kill -0 $pid 2> /dev/null && [ $(el) -lt ${WAIT_S:-560} ]; do sleep 5; done
  if kill -0 $pid 2> /dev/null; then echo "train still running at $(el) s" >> $OUT/times.txt
  else rm -f $RUN.pid; echo "train ended at $(el) s" >> $OUT/times.txt; fi
fi
grep "^start-up" $RUN.train.log 2> /dev/null >> $OUT/times.txt  # each process's start-up (not in wall_s)
[ -f $RUN/metrics.csv ] && tail -2 $RUN/metrics.csv | cut -c1-400 >> $OUT/times.txt
cp $RUN.train.log $OUT/train.log 2> /dev/null
for ck in ${EVAL:-}; do
  [ -f $RUN.pid ] && { echo "eval skipped: training still running" >> $OUT/times.txt; break; }
  case $ck in */*) path=$ck ;; *) path=$RUN/checkpoints/$ck ;; esac  # a path, or a checkpoint of this run
  [ -f $path ] || { echo "no $ck" >> $OUT/times.txt; continue; }
  name=$(basename $(dirname $(dirname $path)))_$(basename ${ck%.pt})
  [ "$path" = "$RUN/checkpoints/$ck" ] && name=${ck%.pt}
  for act in ${EVAL_ACTIONS:-mean}; do
    tag=eval_$name; [ $act = mean ] || tag=${tag}_$act
    timeout ${EVAL_TO:-120} python3 -m rockrl.evaluate checkpoint=$path ${EVAL_SCENARIO:-+scenario=training} \
      episodes=${EVAL_EPISODES:-256} sim.num_envs=256 seed=${EVAL_SEED:-12345} baseline=${BASELINE:-false} \
      policy_action=$act device=cuda:0 hydra.run.dir=$RUN/$tag > $OUT/$tag.log 2>&1
    echo "$tag rc $? at $(el) s: $(grep -iE 'success' $OUT/$tag.log | tail -3 | tr '\n' ' ')" >> $OUT/times.txt
  done
done
tar czf $OUT/run.tar.gz --exclude='*.tfevents*' -C $(dirname $RUN) $(basename $RUN) 2>/dev/null
cat $OUT/times.txt
