# The sim-to-real gap features the paper's discussion asks for: valve dead time and hydraulic lag of a real
# excavator (tens to ~150 ms, randomised per episode), sensor noise, and a vision-based rock estimate that is
# noisy and sometimes missing. Values are typical orders of magnitude, not measurements of a specific machine.
name: sim2real
actuation:
  delay_steps: [1, 6]        # 17-100 ms dead time at 60 Hz
  time_constant: [0.05, 0.15] # s
observation:
  noise_std: 0.01            # 1 % of each observation's range (half-width)
  rock_noise_std: 0.05       # m
  rock_dropout: 0.1
hydraulics:                  # pump limits shared by the cylinders (rockrl/task/realism.py PumpLimit); off = ideal supply
  enabled: false
  max_flow_lpm: 860.0        # L/min, two main pumps ~2 x 430 (65-70 t class: 2 x 400-450 L/min)
  max_power_kw: 320.0        # kW, net engine power (class: 300-350 kW)
  pump_efficiency: 0.85      # hydraulic / engine power (axial-piston pumps ~0.85-0.9)
