# Simulation fidelity "default": the fidelity that passes every physics and calibration test.
# Frames (see README): env-local world frame = base frame at zero tilt: origin at the swing pin,
# x to the REAR of the machine (work area at negative x), z up, y by the right-hand rule.
device: auto            # auto | cpu | cuda | cuda:N
num_envs: null          # null = by_device.<cuda|cpu>.num_envs (conf/config.yaml); the entry points resolve it
control_hz: 60.0        # policy rate (paper: 60 Hz)
gravity: 9.81           # m/s^2, along -z: the soil, the beds it is made in, the rock and the machine's links (machine.gravity reads it)
substeps: auto          # DEM substeps per control step; auto = ceil(control_dt / material stable dt)
dt_fraction: 0.1        # DEM dt as a fraction of the binary contact duration t_c (stable, accurate)
contact_damping: explicit  # explicit | implicit: linearly implicit dashpots (rockrl.sim.contact; opt-in, sim=fast uses it)
bed:                    # the work area in front of the machine (soil bed), metres, base frame
  x_min: -13.5
  x_max: -5.0
  y_half_width: 1.6
  depth: 0.40           # soil depth above the rigid bottom
  surface_z: -1.30      # soil surface height: swing pin ~1.3 m above ground (CAT 365 class)
particle:
  radius: 0.08          # mean soil sphere radius, m
  polydispersity: 0.10  # radii uniform in radius*(1 +- polydispersity)
neighbor:
  skin: 0.5             # Verlet skin as a fraction of the mean radius
  max_neighbors: 24
  # m/s, the speed bound of the rebuild trigger below: a grain flagged for a rebuild may move check_interval - 1
  # more substeps at it before the check rebuilds its list (no effect at check_interval 1). The bucket throws grains
  # at a few m/s, and a grain that outruns the skin misses contacts (then pops out of a deep overlap), so 6 m/s
  max_speed: 6.0
  # every check_interval substeps, the envs where a grain moved more than skin/2 - max_speed * dt *
  # (check_interval - 1) from where its list was built are rebuilt: there only the grains that moved more than
  # reset_share * that trigger get a new reference position, and only the lists within reach of one are rebuilt, so
  # a resting part keeps its lists (rockrl.sim.dem). 3.9x fewer lists built under the shipped policy than a rebuild of
  # every list of a due env, 1.03x its env-steps/s on an H200 (commit eb7d727)
  check_interval: 1
  reset_share: 0.25
  grid_height: null       # m of cells above the bed bottom; null = bed.depth + 1 m
blocks_per_sm: 0        # GPU: the per-grain launches that most threads leave at once (over the awake list; the
                        # rebuild of the due envs) as a grid of this many blocks per SM whose threads loop over the
                        # grains, so a skipped grain costs a loop test, not a share of a block; 0 = a thread per grain.
                        # At 8 on an H200 (commit e971bbd): 1.06x env-steps/s under the fixed command, none under the
                        # shipped policy
sleep:                  # grains at rest skip the force kernel and integration (rockrl.sim.dem; BENCHMARKS.md:
  enabled: true         # 1.5-1.6x faster scripted episodes on a CPU, the same task outcomes within their noise)
  speed: 0.01           # m/s: a grain is quiet while |v| and |omega| r are below this
  after: 28             # quiet substeps (28 = one 60 Hz control step) before it sleeps; a moving list neighbour
                        # or a body's reach (bucket, rock) wakes it at once
contact:                # rigid-body contacts (rockrl.sim.world.ContactSettings documents each); the soil's friction
                        # on the bucket's steel and on the rock is the material's (conf/material/*.yaml `interface`)
  rock_steel_friction: 0.5      # rock on a steel bucket (dry, rough rock)
  rock_ground_friction: 0.6
  rock_restitution: 0.2         # rock vs steel / the rigid ground
  rock_rolling_friction: 0.0    # mu_r of the clump spheres on steel / ground (0: the clump shape alone)
  rock_soil_restitution: 0.15   # rock vs soil grains: stands in for the soil's plastic work
  rock_stiffness: 0.0           # N/m, rock sphere vs steel/ground; 0 = auto (the stiffest the soil step resolves)
  floor_stiffness: 2.0e8        # N/m summed over the bucket probes: the ground under the bed
  rock_max_speed: 30.0          # m/s, beyond that the rock state is flagged as runaway
  rock_bucket_margin: 0.0       # m, extra thickness of the bucket plates for rock spheres
  rock_substeps: 1              # rock substeps per soil substep (multirate rock: its own contacts and step at dt / this)
  # Gauss-Seidel sweeps of the relief valves' solve with each cylinder's load response to the other cylinders' speeds
  # (rockrl.sim.excavator, "Relief valves"); 0 = each valve with its own cylinder's response alone, which meets the
  # load another cylinder's motion presses on it a substep late (single substeps of up to ~100 x relief: BENCHMARKS.md)
  relief_cross_sweeps: 0
cuda_graph: true        # GPU: capture a control step's launches in a CUDA graph and replay it
bed_bank:
  size: 4               # distinct pre-settled beds per material; resets copy one into the env slot
  settle_time: 2.0      # s of simulated settling when a bed is generated
  cache_dir: outputs/cache/beds
