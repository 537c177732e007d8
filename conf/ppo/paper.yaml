# PPO exactly as in the paper's table (Stable-Baselines3 PPO). Keys not in the table take SB3's
# defaults, which the paper used implicitly: n_steps=2048 per env, state-independent log-std
# initialised at 0, orthogonal init (gains sqrt2 / 0.01 policy / 1 value), advantage normalisation
# per minibatch, MSE value loss, no value clipping, Gaussian policy with actions clipped to [-1,1]
# by the env side (the unclipped sample is what PPO's ratio uses, as in SB3), constant lr.
name: paper
hidden_sizes: [128, 128]      # separate policy and value MLPs, each 128x128
activation: tanh
gamma: 0.99
gae_lambda: 0.95
lr: 3.0e-4
lr_schedule: constant         # constant | linear (anneal to 0 over total_steps) | adaptive_kl (rsl_rl, see below)
entropy_coef: 3.0e-4
value_coef: 0.5
max_grad_norm: 0.5
clip_epsilon: 0.2
epochs: 4
# The table's "Mini-batches: 128" is SB3's `batch_size` (SB3 has no "number of minibatches" knob):
# 128 samples per minibatch. Set num_minibatches instead (and minibatch_size=null) to fix the count.
minibatch_size: 128
num_minibatches: null
total_steps: 15000000         # env steps (frames) over all envs
steps_per_env: 2048           # rollout length per env per iteration (SB3 n_steps default)
frames_per_batch: null        # null = steps_per_env * num_envs (capped at total_steps)
normalize_advantage: true
reward_scale: 1.0             # rewards multiplied by this before GAE (1 = the paper)
log_std_init: 0.0             # initial log std of the Gaussian policy (SB3 default)
min_std: 1.0e-4               # floor under the learned std (the scale's clamp; 1e-4, tensordict's, is no floor in effect)
max_std: null                 # a smooth ceiling on the std (rockrl/learn/ppo.py; null: none), above exp(log_std_init)
# global: one learned log-std per action dim, whatever the observation (SB3) | state: the policy MLP outputs the log-std
# too (starting at log_std_init everywhere), so the std can be small where the hold at the goal needs precision and
# large where the approach explores (rockrl/learn/ppo.py)
std_mode: global
ortho_init: true
# Options beyond the paper (defaults = the paper's memoryless MLP policy):
frame_stack: 1                # k > 1: the nets see the last k observations concatenated (TorchRL CatFrames)
policy: mlp                   # mlp | lstm (sb3-contrib RecurrentPPO layout: separate actor/critic LSTMs before the MLPs)
lstm_hidden_size: 256         # LSTM width (RecurrentPPO's default lstm_hidden_size)
lstm_seq_len: 32              # BPTT chunk length in steps (0.53 s at 60 Hz); must divide the rollout length per env
# Options beyond the paper (defaults = the paper / SB3; conf/ppo/scratch.yaml turns them on):
clip_grad: joint              # joint: one clip_grad_norm_ over actor+critic (SB3) | separate: each net to max_grad_norm
desired_kl: 0.01              # KL target of lr_schedule=adaptive_kl: lr/1.5 above 2x, x1.5 below 1/2 (rsl_rl)
lr_bounds: [1.0e-5, 1.0e-2]   # the range adaptive_kl keeps the lr in (rsl_rl's)
clip_value: false             # true: clipped value loss (value within clip_epsilon of the rollout's, rsl_rl)
stagger_episodes: false       # true: training envs' first episodes end at random steps in [1, horizon] (desynchronised)
resume_burn_in: false         # true (with stagger_episodes): a resumed run first collects one horizon without updates
bounds_loss_coef: 0.0         # > 0: c * sum (|mean| - 1.1)^2 beyond the action range (rl_games), so the Gaussian's mean stays where samples differ
# Beyond the paper (rockrl.learn.demos): start PPO from a behaviour-cloned copy of the scripted controller
# (cfg.teacher_policy), rolled in an env of its own before the first iteration. Off = the paper.
demo_init:
  enabled: false
  num_envs: 256                # envs of the demonstration rollout (the training config otherwise)
  rollouts: 1                  # rollouts of task.horizon steps each, all demo envs together (per round)
  dagger_rounds: 0             # then k DAgger rounds: the cloned policy drives, the controller labels (rockrl.learn.demos)
  success_only: true           # clone only the episodes that ended in success (filtered BC)
  epochs: 30                   # passes over the demonstrations (actor and critic alike)
  batch_size: 4096
  lr: 1.0e-3                   # Adam, for the cloning only
  log_std: -1.0                # policy log-std after cloning (std 0.37 of the [-1,1] action range)
  critic: true                 # also fit the critic to the controller's discounted returns
# Beyond the paper (rockrl.learn.demos.ExpertLabels): expert guidance during PPO. The scripted controller runs in shadow
# in the collector and labels every visited state; the loss adds coef x the Gaussian negative log-likelihood of its
# action (std held fixed: (mu - a_e)^2 / (2 std^2)), the weight falling linearly to 0 over decay_steps env steps
# (0 = constant). A DAgger term inside PPO, as DAPG's decaying demonstration term (Rajeswaran et al. 2018) but on
# the policy's own states: it holds PPO near the cloned motion while the advantages refine it. Off = the paper.
guidance:
  enabled: false
  coef: 1.0                    # weight of the expert log-likelihood term next to PPO's surrogate
  decay_steps: 0               # env steps (all envs) over which coef falls linearly to 0; 0 = constant
