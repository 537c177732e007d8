# Dry sand, the unseen material (paper appendix B). Same mapping as dirt.yaml (see its header and
# rockrl/sim/materials.py); cohesion 0 Pa gives no cohesion force.
name: sand
macro:
  cohesion_pa: 0.0               # Pa
  density_kg_m3: 1474.0          # kg/m^3
  max_density_kg_m3: 1800.0      # kg/m^3 (continuum-model parameter, not mapped)
  youngs_modulus_pa: 4.5e6       # Pa
  internal_friction_rad: 0.68    # rad
  dilatancy_rad: 0.16            # rad (continuum-model parameter, not mapped)
  swell_factor: 1.0              # - (continuum-model parameter, not mapped)
  repose_compaction_rate: 1.0    # - (continuum-model parameter, not mapped)
interface:                       # soil against the other bodies (rockrl.sim.world; the calibration blade rig)
  # Coulomb mu of a soil grain on the bucket's steel, mu = tan(delta) (sources: dirt.yaml's interface block,
  # Potyondy 1961: delta/phi roughly 0.5 smooth to 0.8 rough steel; McKyes 1985). 0.45, as dirt: delta = atan(0.45)
  # = 24.2 deg = 0.423 rad, delta/phi = 0.62 of phi = 0.68 rad (39.0 deg)
  steel_friction: 0.45
  # Coulomb mu of a rock clump sphere on a soil grain (grain-level contact), as dirt's 0.60 (dirt's inter-particle
  # friction; sand's own particle.friction is 0.45): delta = atan(0.60) = 31.0 deg = 0.540 rad, delta/phi = 0.79,
  # a rough interface (rough rock surface). Scaled per env by randomization.contact.rock_soil_friction
  rock_friction: 0.60
particle:
  solid_fraction: 0.635          # measured interior packing of a generated bed (CALIBRATION.md; was 0.60)
  coordination_number: 6.0
  friction: 0.45                 # calibrated (CALIBRATION.md; raw 0.55 gave phi 0.71 rad, c -0.3..-0.7 kPa)
  rolling_friction: 0.10
  restitution: 0.50              # dry grains rebound more than moist dirt
  tangential_stiffness_ratio: 0.2857
  cohesion_scale: 1.0            # no effect: cohesion_pa = 0
  stiffness_scale: 1.0          # multiplier on the mapped k_n (1.0 = raw mapping; the oedometer measures E, CALIBRATION.md)
  cohesion_gap_fraction: 0.0
  ground_friction: 0.80
  ground_cohesion_scale: 0.0
  wall_friction: 0.30
  crush_overlap_fraction: 0.3     # overlap (fraction of the smaller radius) beyond which a grain yields; settled beds ~0.02
