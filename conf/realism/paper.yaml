# The paper's setup: commanded cylinder speeds are executed immediately, observations are exact.
# (rockrl/task/realism.py; `realism=sim2real` switches the sim-to-real gap features on.) Named "paper", not "off": YAML reads off as false.
name: paper
actuation:
  delay_steps: [0, 0]       # dead time between command and valve, control steps, ~ U{lo..hi} per env per episode
  time_constant: [0.0, 0.0] # s, first-order lag of the executed cylinder speed, ~ U(lo, hi) per env per episode
observation:
  noise_std: 0.0            # Gaussian noise on every normalised observation entry (then clipped to [-1, 1])
  rock_noise_std: 0.0       # m, noise of the rock-position estimate (x, z) (a vision system's error)
  rock_dropout: 0.0         # probability per step that the rock estimate is not refreshed (held from before)
hydraulics:                  # pump limits shared by the cylinders (rockrl/task/realism.py PumpLimit); off = ideal supply
  enabled: false
  max_flow_lpm: 860.0        # L/min, two main pumps ~2 x 430 (65-70 t class: 2 x 400-450 L/min)
  max_power_kw: 320.0        # kW, net engine power (class: 300-350 kW)
  pump_efficiency: 0.85      # hydraulic / engine power (axial-piston pumps ~0.85-0.9)
