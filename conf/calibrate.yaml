# Soil calibration: `python -m rockrl.calibrate material=dirt size=small`.
# Config of the calibrate entry point only (the training config stays clean). All lengths in m,
# stresses in Pa, speeds in m/s, times in s of simulated time. The particle radius is the fidelity's
# (sim.particle.radius, 0.08 m for sim=default): sizes change specimen dimensions, never the radius.
defaults:
  - material: dirt
  - sim: default
  - override hydra/job_logging: rockrl
  - _self_

size: small            # small (2-core CPU, minutes) | default (larger specimens, for the GPU machine)
device: cpu            # auto | cpu | cuda | cuda:N
seed: 0                # specimen k of a test uses seed + k
tests: [shear, density, repose, cut, stiffness]   # also: blade (CALIBRATION.md, "Cutting")
fit: false             # true: fit the particle block to the macro table instead (see `fitting`, CALIBRATION.md)

tolerance:             # acceptance windows (CALIBRATION.md)
  friction_angle_rad: 0.05
  cohesion_fraction: 0.25      # cohesive soils: +-25 % of the table
  cohesionless_pa: 500.0       # "near zero" for a table cohesion of 0 Pa
  density_fraction: 0.05
  # vertical cut: no verdict within +-25 % of the critical height H_c = 4c/gamma tan(45 deg + phi/2); one
  # size=small fit scatters by ~+-450 Pa in c (~+-21 % for dirt) and +-0.03 rad in phi (~+-3 % in H_c)
  cut_band_fraction: 0.25
  youngs_fraction: 0.25        # Young's modulus (oedometer, loading branch): +-25 % of the table
  blade_fraction: 0.30         # blade: steady horizontal force within +-30 % of the FEE's

fitting:               # fit=true: CMA-ES (the `cma` package) over the particle block
  # particle keys fitted, of those SoilDEM varies per env (friction, cohesion_scale, rolling_friction);
  # cohesion_scale is dropped where the table's c is 0
  params: [friction, cohesion_scale]
  match: [friction_angle_rad, cohesion_pa]   # table quantities in the objective
  seeds: 4             # specimen seeds per normal stress; phi and c are the means of the per-seed fits
  popsize: 4           # candidates per generation (each its own specimens, all in one batched SoilDEM)
  max_generations: 8
  sigma0: 0.3          # initial CMA step in log(value): x1.35
  cma_seed: 1
  bounds:              # search range of each parameter
    friction: [0.05, 1.5]
    cohesion_scale: [0.05, 10.0]
    rolling_friction: [0.005, 0.5]
    stiffness_scale: [0.2, 20.0]
  # true: then particle.stiffness_scale (k_n) to the table's Young's modulus with the oedometer, candidates in sequence
  # (k_n sets dt, global to a SoilDEM); each candidate's DEM substeps per control step are reported (~sqrt(scale))
  stiffness: false
  stiffness_evals: 4   # oedometer runs at most (a secant on log E against log scale)
  tolerance:           # the fit is done when the best candidate's means are within these
    friction_angle_rad: 0.03
    cohesion_fraction: 0.15
    cohesion_pa_below_1kpa: 150.0   # absolute tolerance where the table's c < 1 kPa
    youngs_fraction: 0.25           # fitting.stiffness: E within +-25 % of the table

sizes:
  small:
    shear:
      length: 1.6              # 10 grain diameters
      width: 1.6
      height: 0.96             # split at mid-height
      normal_stresses_pa: [2000.0, 4000.0, 6000.0, 8000.0, 10000.0, 12000.0, 14000.0, 16000.0]
      replicates: 2            # specimens (own seed, own env) per normal stress: fit scatter / sqrt(2)
      consolidation_time: 2.0    # cap; ends when the normal force is within 3 % of target
      approach_speed: 0.1
      servo_time: 0.05         # lid force relaxation time
      servo_max_speed: 0.3
      shear_speed: 0.05        # quasi-static: inertial number ~1e-2 at 3 kPa
      max_displacement_fraction: 0.12
      samples: 40
    fit_shear:                 # the fit's specimens: the differences from `shear` (CPU: many candidates)
      length: 1.28
      width: 1.28
      normal_stresses_pa: [3000.0, 9000.0, 15000.0]
      shear_speed: 0.08
      samples: 24
    density:
      length: 2.4
      width: 2.4
      depth: 1.2
    repose:
      side: 1.12               # column footprint (square); covers the disk
      height: 1.6
      platform_radius: 0.79    # disk of the fixed-base heap (5 grain diameters)
      platform_height: 0.5     # disk centres above the ground: the overflow falls off
      duration: 3.0
    cut:
      side: 0.8
      height: 0.4              # the bed depth: the wall of a bucket's trench
      duration: 2.0
    stiffness:                 # oedometer: the shear box, frames at rest (rockrl.calibrate.oedometer)
      length: 1.6
      width: 1.6
      height: 0.96
      stresses_pa: [4000.0, 8000.0, 12000.0, 16000.0]   # loading: the shear test's working range
      unload_to_pa: 8000.0     # then unloading: the elastic branch
      replicates: 2            # specimens (own seed, own env)
      poisson_ratio: 0.3       # E = M (1 + nu)(1 - 2 nu)/(1 - nu): 0.3, within the 0.25-0.35 of loams and sands
      consolidation_time: 2.0  # cap per level; a level ends when the lid force is within 3 % of its target
      hold_time: 0.2           # then the lid height is averaged over this
      approach_speed: 0.1
      servo_time: 0.05
      servo_max_speed: 0.3
    blade:                     # flat blade vs the Fundamental Earthmoving Equation (rockrl.calibrate.blade_cut)
      rake_deg: 60.0           # from the horizontal, the blade leaning back from its tip (60-90)
      width: 1.0               # the bed's width: the blade spans it between frictionless walls (plane strain)
      speed: 0.3
      depths_diameters: [5.0]  # cut depths in grain diameters of the fidelity's radius (0.8 m at r = 0.08 m)
      finer_radii: []          # further runs at these radii (m), the same depths in m
      replicates: 4            # specimens (own seed, own env) per depth: specimens differ by ~+-5 % in H
      friction: null           # blade-soil Coulomb friction; null = material.interface.steel_friction (the bucket's)
      half_thickness_radii: 0.25   # plate half-thickness (rounded edges), in grain radii
      freeboard_depths: 0.0    # the face's top above the surface, in depths (0: soil spills over its top)
      travel_depths: 2.0       # blade travel, in depths of the deepest cut
      steady_from_depths: 1.0  # the steady part of the travel starts here (in depths)
      margin_depths: 0.5       # bed beyond the failure plane's outcrop at the end of the travel
      below_tip_diameters: 2.0 # soil under the cut
      samples: 40
  default:
    shear:
      length: 2.4
      width: 2.4
      height: 1.6
      normal_stresses_pa: [2000.0, 4000.0, 6000.0, 8000.0, 10000.0, 12000.0, 14000.0, 16000.0]
      replicates: 2
      consolidation_time: 2.0
      approach_speed: 0.1
      servo_time: 0.05
      servo_max_speed: 0.3
      shear_speed: 0.05
      max_displacement_fraction: 0.12
      samples: 60
    fit_shear: {}              # the fit shears the full specimens
    density:
      length: 3.2
      width: 3.2
      depth: 1.6
    repose:
      side: 2.26
      height: 3.2
      platform_radius: 1.6
      platform_height: 0.5
      duration: 5.0
    cut:
      side: 1.6
      height: 0.4
      duration: 2.0
    stiffness:
      length: 2.4
      width: 2.4
      height: 1.6
      stresses_pa: [4000.0, 8000.0, 12000.0, 16000.0]
      unload_to_pa: 8000.0
      replicates: 4
      poisson_ratio: 0.3
      consolidation_time: 2.0
      hold_time: 0.2
      approach_speed: 0.1
      servo_time: 0.05
      servo_max_speed: 0.3
    blade:
      rake_deg: 60.0           # from the horizontal, the blade leaning back from its tip (60-90)
      width: 1.0               # the bed's width: the blade spans it between frictionless walls (plane strain)
      speed: 0.3
      depths_diameters: [5.0]  # cut depths in grain diameters of the fidelity's radius (0.8 m at r = 0.08 m)
      finer_radii: [0.0533, 0.04]  # further runs at these radii (m), the same depths in m
      replicates: 2            # specimens (own seed, own env) per depth
      friction: null           # blade-soil Coulomb friction; null = material.interface.steel_friction (the bucket's)
      half_thickness_radii: 0.25   # plate half-thickness (rounded edges), in grain radii
      freeboard_depths: 0.0    # the face's top above the surface, in depths (0: soil spills over its top)
      travel_depths: 2.0       # blade travel, in depths of the deepest cut
      steady_from_depths: 1.0  # the steady part of the travel starts here (in depths)
      margin_depths: 0.5       # bed beyond the failure plane's outcrop at the end of the travel
      below_tip_diameters: 2.0 # soil under the cut
      samples: 40

hydra:
  run:
    dir: outputs/calibrate/${material.name}_${size}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
