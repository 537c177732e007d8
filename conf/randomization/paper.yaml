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
