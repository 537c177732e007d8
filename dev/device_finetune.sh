#!/usr/bin/env bash
# On the GPU machine, after ../shared/device/README.md's calls A and B (PYTHONPATH=$PWD:/tmp/site): fine-tune the shipped policy with the teacher's guidance for FT_S seconds (SIGINT -> atomic checkpoint),
# then evaluate it over 256 episodes per scenario. FT_OVERRIDES (default: randomization=material, the contact-parameter
# domain randomisation, sand stays unseen: its cohesion 0 and E 4.5 MPa lie outside the ranges) go to the
# training only. The teacher is cfg.teacher_policy (the memoryless early-curl one).
# Every 15 iterations the policy is validated on 256 fixed episodes (logger.validate_*, seed 1e6: none of the
# evaluation's); the evaluation then runs on checkpoints/best.pt, the best validated weights (the same
# fine-tune 44 iterations longer scored 0.84 in sand instead of 0.91, RESULTS.md).
# The run (weights, config, metrics) in $OUT/ft_ckpt.tar.gz, its evaluation in $OUT/ft_eval.tar.gz
set -u
export ROCKRL_COMMIT=${ROCKRL_COMMIT:-unknown}
RUN=$PWD/outputs/gpu_ft6
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $OUT/gpu.txt
timeout -s INT ${FT_S:-380} python3 -m rockrl.train ppo=gpu init_from=assets/policies/rockrl_ppo.pt sim.num_envs=2048 \
  ppo.lr=1e-4 ppo.lr_schedule=constant ppo.total_steps=40000000 logger.progress_bar=false device=cuda:0 \
  logger.validate_interval=15 logger.validate_envs=256 logger.validate_episodes=256 \
  ${FT_OVERRIDES-randomization=material} hydra.run.dir=$RUN > $OUT/train.log 2>&1
echo "train rc $? at $(( $(date +%s) - ${T0:-0} )) s" >> $OUT/gpu.txt
# the weights come back even if the evaluation below runs past the call's limit
tar czf $OUT/ft_ckpt.tar.gz --exclude="*.tfevents*" --exclude=eval -C outputs gpu_ft6 2>/dev/null
CK=$RUN/checkpoints/best.pt; [ -f $CK ] || CK=$RUN/checkpoints/last.pt  # stopped before the first validation
echo "evaluating $CK ($(cat $RUN/best.json 2>/dev/null | tr -d '\n '))" >> $OUT/gpu.txt
python3 -m rockrl.evaluate checkpoint=$CK scenario=all episodes=256 sim.num_envs=256 \
  device=cuda:0 hydra.run.dir=$RUN/eval > $OUT/eval.log 2>&1
echo "eval rc $? at $(( $(date +%s) - ${T0:-0} )) s" >> $OUT/gpu.txt
tar czf $OUT/ft_eval.tar.gz -C $RUN eval 2>/dev/null  # the weights went back above
ls -la $OUT >> $OUT/gpu.txt
