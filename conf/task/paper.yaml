# The rock-capturing task exactly as in the paper (section 3.4-3.6, table "Parameters used in the
# guidance reward and task conditions"). Frames: base frame at the swing pin, x to the rear.
#   r = -(x_r-x_g)^2/w1 - (z_r-z_g)^2/w2 - ||a (.) f||^2/w3 - ||a_t-a_{t-1}||^2/w4 - (theta^2+phi^2)/w5
#       + goal_reward * C_goal
# with a the normalised action in [-1,1] and f the cylinder forces in kN.
name: paper
horizon: 500              # control steps per episode (500 @ 60 Hz = 8.3 s)
w1: 13.0                  # x distance rock CoM - goal, m^2
w2: 8.0                   # z distance rock CoM - goal, m^2
w3: 120000.0              # 3 * 200^2: energy-like term ||a (.) f||^2, f in kN (see `energy` below)
w4: 12.0                  # action rate ||a_t - a_{t-1}||^2
w5: 1.0                   # cabin tilt theta^2 + phi^2, rad^2
goal_reward: 5.0          # bonus per step while C_goal holds
delta_prox: 0.2           # m: |x_r-x_g| < delta_prox and |z_r-z_g| < delta_prox (C_proximity)
# Beyond the paper: the C_proximity tolerance of the training reward (goal term and the training window's success),
# tighter than the judged delta_prox: a policy drawn to the edge of the box that pays aims inside the judged one.
# Validation and rockrl.evaluate always judge at delta_prox. null = delta_prox (the paper).
train_delta_prox: null    # m, in (0, delta_prox]
delta_tilt: 0.1           # rad: |theta| < delta_tilt and |phi| < delta_tilt (C_tilting)
x_truncate: -13.0         # m: truncate when x_rock < x_truncate (too far from the machine)
y_truncate: 1.0           # m: truncate when |y_rock| > y_truncate (out of the manipulator plane)
# Diagnostic only (not in the reward, not a termination): the rock counts as "thrown" when its CoM
# speed exceeds this. 4 m/s is above the impact speed of the initial 0.5 m drop (sqrt(2 g 0.5) =
# 3.1 m/s), so the drop is never flagged, and above the bucket-tip speeds reached under the
# cylinder speed limits in normal carrying (~1-3 m/s).
rock_thrown_speed: 4.0    # m/s
action_scale: [0.3, 0.3, 0.2]   # m/s per unit action: boom, arm, bucket cylinder speed limits
# Success (reported as ("episode","success")): C_goal holds at the episode's last step; the env also
# reports ("episode","ever_success"): C_goal held at some step.
# --- beyond the paper (the defaults keep the paper's task) ---
# Failure penalty: subtracted once (reward term "failure") on the step where an episode fails: the rock
# left the workspace (x_truncate / y_truncate), the sim faulted, or the horizon came without C_goal.
failure_penalty: 0.0      # >= 0; 0 = paper
goal_centre_reward: 0.0   # >= 0; 0 = paper. Per step in C_goal: this x (1 - max(|dx|, |dz|) / delta_prox), 0 on the box's edge
# Observation: paper = the paper's 17 entries, each min-max normalised over its range (positions over the 12 m x 7 m
# workspace box); relative = those 17 plus rock CoM - goal and bucket centre - rock CoM (x, z) over +-2 m, so the
# 0.2 m goal tolerance is 0.1 of an input's range instead of 0.03 (rockrl.task.env.normalise_observation).
observation: paper
# Safety metric (episode info max_bucket_speed_near_cabin, evaluate): peak bucket-centre speed while the
# bucket centre is within this distance of the swing pin (the cabin sits beside the boom foot; 4 m covers
# the cab and the operator's side of the house of a 365-class machine). Not in the reward.
cabin_radius: 4.0         # m
# Goal-tolerance curriculum (training only): delta_prox shrinks linearly from start_delta_prox at 0 env
# steps to the training tolerance (train_delta_prox, else the paper's delta_prox 0.2 m) at `steps` env steps
# (all envs together), then stays. The training loops (rockrl.train, rockrl.train_sb3) set it once per batch;
# evaluation always uses delta_prox.
# While it is looser, the training success rates in metrics.csv use the looser tolerance.
curriculum:
  enabled: false
  start_delta_prox: 0.6   # m
  steps: 5000000          # env steps to reach delta_prox (a third of the paper's 15M)
# Reading of the energy term (rockrl.task.reward): literal = ||a (.) f||^2 / w3 with a normalised in [-1, 1], the formula
# as printed (the paper); power = ||a (.) v_max (.) f||^2 / w3 with v_max = action_scale (m/s): a cylinder's power
# in kW, normalised by w3 = 3 * 200^2 (~200 kW per cylinder). Episode info reports both readings' sums either way.
energy: literal
# Potential-based shaping (rockrl.task.reward.ShapingParams), the separate reward term "shaping" = gamma Phi(s') - Phi(s),
# Phi(s) = -bucket_coef |bucket centre - rock CoM| - goal_coef |rock CoM - goal| (x-z plane, m). It keeps the
# optimal policy; it adds a signal before the rock moves. Off = the paper.
shaping:
  enabled: false
  bucket_coef: 1.0        # per m
  goal_coef: 0.0          # per m
  gamma: null             # the discount in gamma Phi(s'); null = ppo.gamma (as it must be for the invariance)
