# Cohesive dirt, the training soil (paper appendix A). `macro` is the paper's table verbatim;
# `particle` holds the DEM particle-level parameters. rockrl/sim/materials.py derives the rest in code:
#   particle density = density / solid_fraction          (1474 / 0.645 = 2285 kg/m^3)
#   k_n = E 5 pi r (4 + a) / (solid_fraction Z (2 + 3 a)), a = k_t/k_n  (random packing has modulus E)
#   cohesion force F = cohesion_scale * c pi d^2 / (solid_fraction * coordination_number * tan(phi_int))
#                                                        (Rumpf tensile strength + Mohr-Coulomb cut-off)
#   damping ratio from restitution (exact relation of the clamped dashpot), dt = dt_fraction * t_c
# Particle values checked by virtual lab tests: see CALIBRATION.md (python -m rockrl.calibrate).
name: dirt
macro:
  cohesion_pa: 2100.0            # bulk cohesion, Pa
  density_kg_m3: 1474.0          # bulk density, kg/m^3
  max_density_kg_m3: 2000.0      # fully compacted density, kg/m^3 (continuum-model parameter, not mapped)
  youngs_modulus_pa: 1.0e6       # Pa
  internal_friction_rad: 0.70    # rad
  dilatancy_rad: 0.23            # rad (continuum-model parameter, not mapped)
  swell_factor: 1.10             # - (continuum-model parameter, not mapped)
  repose_compaction_rate: 24.0   # - (continuum-model parameter, not mapped)
interface:                       # soil against the other bodies (rockrl.sim.world; the calibration blade rig)
  # Coulomb mu of a soil grain on the bucket's steel (and the blade rig's, conf/calibrate.yaml), mu = tan(delta),
  # delta the soil-steel interface friction angle. Potyondy (1961, "Skin friction between various soils and
  # construction materials", Geotechnique 11(4), 339-353) found delta/phi of roughly 0.5 (smooth steel) to 0.8
  # (rough steel); McKyes (1985, "Soil Cutting and Tillage") uses the soil-metal delta in the tool forces (the FEE,
  # CALIBRATION.md). 0.45: delta = atan(0.45) = 24.2 deg = 0.423 rad, delta/phi = 0.60 of phi = 0.70 rad (40.1 deg).
  # A grain-level mu: the bulk delta mobilised on a blade is lower (0.25-0.29 rad, grains roll; CALIBRATION.md)
  steel_friction: 0.45
  # Coulomb mu of a rock clump sphere on a soil grain: a grain-level contact, 0.60 = dirt's inter-particle friction
  # (particle.friction). delta = atan(0.60) = 31.0 deg = 0.540 rad, delta/phi = 0.77: a rough-interface value (a
  # rock's rough surface; the rough end of Potyondy's range). Scaled per env by randomization.contact.rock_soil_friction
  rock_friction: 0.60
particle:
  solid_fraction: 0.645          # measured interior packing of a generated bed (CALIBRATION.md; was 0.60)
  coordination_number: 6.0       # mean contacts per particle at that packing (Rumpf's Z)
  friction: 0.60                 # inter-particle Coulomb mu; meets phi 0.70 rad with mu_r 0.10 (CALIBRATION.md)
  rolling_friction: 0.10         # mu_r, type-C rolling resistance (stands in for grain angularity)
  restitution: 0.30              # moist soil grains are strongly dissipative
  tangential_stiffness_ratio: 0.2857   # k_t / k_n = 2/7: tangential mode as fast as the normal one
  cohesion_scale: 1.2            # multiplier on the Rumpf cohesion force: 1.0 gave c = 1761 Pa (mean of 5 fits), CALIBRATION.md
  stiffness_scale: 1.0          # multiplier on the mapped k_n (1.0 = raw mapping; the oedometer measures E, CALIBRATION.md)
  cohesion_gap_fraction: 0.05    # cohesion acts up to this gap, as a fraction of the mean radius
  ground_friction: 0.80          # rigid bed bottom: rough (it stands for more soil)
  ground_cohesion_scale: 1.0     # bottom holds soil like soil does
  wall_friction: 0.30            # side walls of the bed box
  crush_overlap_fraction: 0.3     # overlap (fraction of the smaller radius) beyond which a grain yields; settled beds ~0.02
