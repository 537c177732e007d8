# The paper's task (task=paper) with two departures for learning from scratch (rockrl.task.reward):
# - the energy term read as power: ||a (.) v_max (.) f||^2 / w3 with a in m/s (v_max = action_scale), f in kN, so
#   w3 = 3 * 200^2 normalises ~200 kW per cylinder. Read literally (a normalised) a full boom command costs ~6.5 per
#   step against the goal's 5, and a fresh policy learns to stand still (RESULTS.md: return up, success 0).
#   Episode info reports both readings (term_energy_literal, term_energy_power) and return_paper[_literal].
# - potential-based shaping from the simulated state (separate reward term "shaping", not in return_paper):
#   Phi(s) = -bucket_coef |bucket centre - rock CoM| - goal_coef |rock CoM - goal| (x-z, m), gamma = ppo.gamma. The
#   paper's distance terms see the rock only (no signal until the rock moves) and are quadratic (a gradient of
#   ~0.03 per m inside 0.2 m of the goal); the linear potential pays for approaching the rock and for the last
#   decimetres. Potential-based: the optimal policies stay the paper reward's. Coefficients not tuned yet.
# - the relative observation (task.observation: relative): the paper's 17 entries plus rock CoM - goal and bucket
#   centre - rock CoM over +-2 m. In the paper's normalisation the 0.2 m goal tolerance is 0.03 of an input's range
#   (a 12 m box); here 0.1. A policy carries its layout: rockrl.evaluate runs a checkpoint with the one it learned on.
# Everything else (weights, thresholds, horizon, truncation, success) is the paper's.
defaults:
  - paper
  - _self_
name: power
energy: power
observation: relative
shaping:
  enabled: true
  bucket_coef: 1.0        # per m of bucket centre to rock CoM: ~0.017 per step at 1 m/s of approach (60 Hz)
  goal_coef: 2.0          # per m of rock CoM to goal
  gamma: null             # = ppo.gamma
