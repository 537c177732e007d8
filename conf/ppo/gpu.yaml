# PPO for thousands of envs on one GPU (e.g. 4096). Same networks and loss as the paper, batched the
# way massively parallel PPO is run (Rudin et al. 2021, Isaac Lab rsl_rl defaults): short rollouts per
# env (32 steps = 0.53 s at 60 Hz; GAE with lambda 0.95 bootstraps the rest), a few large minibatches,
# 5 epochs, linear lr annealing. The env already normalises observations to [-1,1], so there is no
# observation normaliser. Rewards are scaled by 0.1: returns with gamma 0.99 reach ~500 (5 per step at
# the goal), and a value head regressing O(50) targets trains more stably than O(500) with lr 3e-4.
# These are starting values from those references, not tuned on this env yet: measure and update.
defaults:
  - paper
  - _self_
name: gpu
lr_schedule: linear
epochs: 5
minibatch_size: null
num_minibatches: 4
steps_per_env: 32
reward_scale: 0.1
# Warm start (rockrl.learn.demos): clone the scripted controller from 256 demonstration episodes before the first
# iteration, then 6 DAgger rounds (the cloned policy drives, the controller labels; each round one rollout of
# the 256 demo envs, ~12 s of sim on an H100), then PPO. Plain cloning reached 0.02 closed-loop success at default fidelity (H100, RESULTS.md) against
# the controller's 0.96; 6 DAgger rounds raised a sim=ci clone from 0/16 to 11/16 on new episodes (controller
# 12/16; dev/clone_check.py, RESULTS.md). PPO then explores with std 0.08 (log_std -2.5): sampling the
# clone at std 0.37 cut its success from 0.88 to 0.38, at 0.05 only to 0.75 (sim=ci, RESULTS.md).
demo_init:
  enabled: true
  dagger_rounds: 6
  log_std: -2.5
# Expert guidance during PPO (rockrl.learn.demos.ExpertLabels): the controller keeps labelling the policy's states and PPO
# adds their Gaussian log-likelihood (coef 1, constant; the lr anneals to 0). Without it PPO unlearned the clone
# (training success 0.69 -> 0.33 in 41k steps, sim=ci CPU, RESULTS.md); with an MSE term of weight 1 (~78x weaker
# at std 0.08) the first 48 training episodes succeeded 0.23, with this term 0.56 (34 episodes), same clone
# (sim=ci, 16 envs; small samples, RESULTS.md).
guidance:
  enabled: true
  coef: 1.0
  decay_steps: 0
