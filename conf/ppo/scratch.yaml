# PPO from scratch at GPU scale: no demonstrations, no guidance, no teacher labels, nothing of the scripted
# controller. `python -m rockrl.train ppo=scratch` also selects task=power (the energy term as power, potential-based
# shaping and the relative observation, conf/task/power.yaml); give `task=paper` after it to train on the literal
# reward. Values from massively parallel PPO (Rudin et al. 2021, legged_gym / rsl_rl: 24 steps per env, 4
# minibatches, 5 epochs, lr 1e-3 adapted to a KL of 0.01, lambda 0.95, init std 1, grad norm 1) and from earlier
# from-scratch runs (gamma 0.995 found the goal; the energy as power and separate clipping kept learning; RESULTS.md).
defaults:
  - gpu
  - override /task@_global_.task: power   # the group task, at the top level (this file's package is ppo)
  - _self_
name: scratch
gamma: 0.995                  # a goal ~380 steps away weighs 0.15 (0.02 at 0.99)
gae_lambda: 0.95
lr: 1.0e-3                    # the start: adaptive_kl moves it within lr_bounds
lr_schedule: adaptive_kl      # rsl_rl: lr / 1.5 when KL > 2 desired_kl, x 1.5 when KL < desired_kl / 2
desired_kl: 0.01
# Below rsl_rl's 1e-2 ceiling. With it, seed 1 found the goal and lost it while the rate sat at 4.4e-3 .. 6.7e-3 (the
# mean KL on target: the near-goal states where precision pays are a small share of the batch): 0.16 and 0.22 at ten
# minutes; with the rate held at or below 2e-3, 0.99 (RESULTS.md, runs G, H, I)
lr_bounds: [1.0e-5, 2.0e-3]
entropy_coef: 0.005
value_coef: 1.0
max_grad_norm: 1.0
clip_grad: separate           # each net clipped on its own: the critic's large gradient no longer shrinks the actor's
# Value clipping (rsl_rl) stays off: it lets a value move by clip_epsilon = 0.2 per iteration, and this task's values
# are O(10-100) at reward_scale 0.1 (rsl_rl's legged rewards are scaled by dt: values O(1)).
clip_value: false
epochs: 5
minibatch_size: null
num_minibatches: 4
steps_per_env: 24             # 0.4 s at 60 Hz; stagger_episodes spreads the episodes' phases over the batch
stagger_episodes: true        # first episodes end at uniform steps in [1, 500]: no synchronised resets
resume_burn_in: true          # a resume resets all envs: one horizon (21 batches) without updates spreads them again
reward_scale: 0.1
# rl_games' bounds loss (rockrl.learn.ppo): without it the arm's and the bucket's means drift to ~2 (the env clips at 1),
# nearly every sample runs the same full-speed command and the policy can no longer learn where to stop them
# (RESULTS.md, "PPO from scratch": with it the means stay within ~1.3)
bounds_loss_coef: 1.0
log_std_init: 0.0             # std 1 of the [-1, 1] action range (rsl_rl init_noise_std 1)
# The log-std an output of the policy network (rockrl.learn.ppo), not one vector for every state. On seed 0 the
# 10-minute checkpoint's success went from 0.51 (run C, global std) to 0.91 with it (RESULTS.md, run F). The trained
# policy's boom std narrows by a third near the goal (where the boom places the rock) and its bucket's widens (the
# bucket rests at its stop there); one std vector cannot do both
std_mode: state
total_steps: 30000000         # ~20-25 min on one H100 at 20-25k env steps/s (stop earlier with Ctrl-C: last.pt)
demo_init:
  enabled: false
guidance:
  enabled: false
