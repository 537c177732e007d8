# Loose sandy gravel: a third preset, made with the same machinery as dirt/sand to show how
# to add a soil. How to add your own:
#   1. write `macro:` from a lab/field table (SI units; the four continuum-only keys are carried, not mapped);
#   2. start `particle:` from the closest preset; keep solid_fraction at the bed generator's measured
#      interior packing (0.635-0.645, CALIBRATION.md) unless `tests=[density]` says otherwise; write
#      `interface:` (the soil's friction on the bucket's steel and on the rock, sourced as in dirt.yaml);
#   3. run `python -m rockrl.calibrate material=<name> size=small`; adjust friction / rolling_friction
#      (friction angle) and cohesion_scale (cohesion) until the table is met; record the run in CALIBRATION.md.
# Macro values: typical textbook values for a loose, clean sandy gravel (e.g. Das, Principles of
# Geotechnical Engineering: phi 35-45 deg, c = 0, dry unit weight 16-19 kN/m^3); E is the low end of
# loose gravel (10-30 MPa, lower than real dense gravel to keep the DEM step affordable: dt ~ 1/sqrt(E)).
# Grains are the fidelity's 0.08 m spheres, so "gravel" here means its bulk behaviour, not its grain size.
# STATUS (CALIBRATION.md): density, repose and cut pass. With the fixed upper shear frame the soil wedged in it
# (fit r^2 0.74-0.85, phi 0.685-0.715 rad vs 0.75); with the floating frame (27070e2) phi 0.771 rad (pass),
# c -888 Pa (just outside +-500), r^2 0.975, these particles unchanged; the mu / mu_r search is still to do.
name: gravel
macro:
  cohesion_pa: 0.0               # Pa
  density_kg_m3: 1800.0          # kg/m^3
  max_density_kg_m3: 2100.0      # kg/m^3 (continuum-model parameter, not mapped)
  youngs_modulus_pa: 1.0e7       # Pa
  internal_friction_rad: 0.75    # rad (43 deg)
  dilatancy_rad: 0.20            # rad (continuum-model parameter, not mapped)
  swell_factor: 1.10             # - (continuum-model parameter, not mapped)
  repose_compaction_rate: 1.0    # - (continuum-model parameter, not mapped)
interface:                       # soil against the other bodies (rockrl.sim.world; the calibration blade rig)
  # Coulomb mu of a soil grain on the bucket's steel, mu = tan(delta) (sources: dirt.yaml's interface block,
  # Potyondy 1961: delta/phi roughly 0.5 smooth to 0.8 rough steel; McKyes 1985). 0.45, as dirt and sand:
  # delta = atan(0.45) = 24.2 deg = 0.423 rad, delta/phi = 0.56 of phi = 0.75 rad (43.0 deg), inside that range
  # (kept while the particle block is not calibrated, see STATUS)
  steel_friction: 0.45
  # Coulomb mu of a rock clump sphere on a soil grain (grain-level contact), as dirt's 0.60 (dirt's inter-particle
  # friction): delta = atan(0.60) = 31.0 deg = 0.540 rad, delta/phi = 0.72, a rough interface (rough rock surface).
  # Scaled per env by randomization.contact.rock_soil_friction
  rock_friction: 0.60
particle:
  solid_fraction: 0.635          # the bed generator's interior packing, as sand (CALIBRATION.md)
  coordination_number: 6.0
  friction: 0.60                 # first guess, not yet calibrated (see STATUS)
  rolling_friction: 0.15         # angular grains: more rolling resistance than sand (first guess)
  restitution: 0.50
  tangential_stiffness_ratio: 0.2857
  cohesion_scale: 1.0            # no effect: cohesion_pa = 0
  stiffness_scale: 1.0          # multiplier on the mapped k_n (1.0 = raw mapping; the oedometer measures E, CALIBRATION.md)
  cohesion_gap_fraction: 0.0
  ground_friction: 0.80
  ground_cohesion_scale: 0.0
  wall_friction: 0.30
  crush_overlap_fraction: 0.3     # overlap (fraction of the smaller radius) beyond which a grain yields; settled beds ~0.02
