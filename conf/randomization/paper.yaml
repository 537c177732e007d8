# Per-episode randomisation, paper table "Randomized parameters" and appendix A.
name: paper
goal_mean: [-7.0, 1.5]        # m, (x, z) in the base frame
goal_std: 0.1                 # m, isotropic: Sigma = diag(0.1^2, 0.1^2)
goal_disc_radius: 0.3         # m, samples outside the disc around goal_mean are projected onto its edge
rock_density_mean: 2000.0     # kg/m^3
rock_density_std: 85.0        # kg/m^3
rock_x_range: [-11.5, -8.0]   # m, rock CoM x ~ U(low, high)
rock_y: 0.0                   # m
drop_height: 0.5              # m above the soil surface (appendix A), avoids initial soil contact
geometry: uniform             # rock geometry ~ U{cfg.rocks entries}
random_yaw: false             # true: each rock enters at a uniform random yaw; false = the paper (its mesh orientation)
# Domain randomisation of contact parameters (beyond the paper; rockrl/task/randomization.py). Per episode and per
# env each multiplier ~ U(low, high) scales the configured material's value; enabled: false = the paper's fixed
# material (bitwise). `randomization=material` switches it on with these ranges. Bulk effect on dirt (CALIBRATION.md):
# friction x [0.8, 1.2] -> phi 0.69-0.74 rad; cohesion x [0.5, 1.5] -> c 1250-3000 Pa (direct shear, size=small).
contact:
  enabled: false
  soil_friction: [0.8, 1.2]        # x soil-soil Coulomb mu (material.particle.friction)
  soil_cohesion: [0.5, 1.5]        # x soil-soil cohesion force (Rumpf mapping of material.macro.cohesion_pa)
  rock_soil_friction: [0.8, 1.2]   # x rock-soil mu (the material's: material.interface.rock_friction)
  rock_steel_friction: [0.8, 1.2]  # x rock-bucket mu (sim.contact.rock_steel_friction)
