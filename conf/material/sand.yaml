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
