# The rock-capturing task exactly as in the paper (section 3.4-3.6, table "Parameters used in the
# guidance reward and task conditions"). Frames: base frame at the swing pin, x to the rear.
#   r = -(x_r-x_g)^2/w1 - (z_r-z_g)^2/w2 - ||a (.) f||^2/w3 - ||a_t-a_{t-1}||^2/w4 - (theta^2+phi^2)/w5
#       + goal_reward * C_goal
# with a the normalised action in [-1,1] and f the cylinder forces in kN.
name: paper
horizon: 500              # control steps per episode (500 @ 60 Hz = 8.3 s)
w1: 13.0                  # x distance rock CoM - goal, m^2
w2: 8.0                   # z distance rock CoM - goal, m^2
w3: 120000.0              # 3 * 200^2: energy-like term ||a (.) f||^2, f in kN
w4: 12.0                  # action rate ||a_t - a_{t-1}||^2
w5: 1.0                   # cabin tilt theta^2 + phi^2, rad^2
goal_reward: 5.0          # bonus per step while C_goal holds
delta_prox: 0.2           # m: |x_r-x_g| < delta_prox and |z_r-z_g| < delta_prox (C_proximity)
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
