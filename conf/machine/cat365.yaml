# CAT 365-class excavator (66 t, 3.8 m^3 bucket): linkage geometry, masses, cylinders, tracks, start table.
#
# Frames: base frame = origin at the swing pin, x to the REAR of the machine (work area at -x), z up; the
# manipulator moves in the x-z plane. Ground / soil surface at z = -1.30 (swing pin ~1.3 m above ground).
# Link-local points are written [along, height]: the link laid horizontal, pointing at the work area (-x),
# "along" measured from the link's proximal pin toward its distal pin, "height" upward. For the bucket this is
# frame B with x_B = along, z_B = -height (pin at the origin, tip at [tip_radius, 0]; the mouth faces +z_B, i.e.
# down when the bucket is laid tip-forward, and the shell bulges to -z_B, see rockrl/sim/geometry.py).
#
# Where the numbers come from: spec-sheet class figures of CAT 365/374-class machines (operating weight
# 65,960 kg from the paper; boom 7.0-7.8 m, stick 3.3-3.9 m, 3.8 m^3 bucket with ~2.0 m tip radius, reach at
# ground ~13 m, digging depth 8-9.6 m, 35 MPa main relief), and, for the pin positions the spec sheets do not
# give, a design fit done once offline: the free pins, the arm-cylinder lever
# and the reference lengths were fitted (differential evolution, then rounded to cm) so that
#   * reach at ground level ~13 m and max digging depth ~8.5 m result from the strokes below,
#   * every row of the paper's appendix-A start table puts the bucket above the soil and above and beyond the
#     rock (tests/test_excavator.py::test_initial_table_rows_clear_the_rock).
#   * cylinder lengths stay within realistic retracted/extended ratios (extended/retracted <= 1.75).
# The three reference lengths (which only say where q = 0 lies; the paper does not give them) were then refitted
# by a grid search (scripts/fit_reference_lengths.py) so that the table rows put the tip 1.5 m beyond the rock's
# centre and 1.0 m above the soil with the bucket pointing down, as in the paper's schematic (its fig. A: bucket
# pre-positioned just above and behind the rock). Result: tip 1.0-2.0 m beyond the rock centre, 0.5-1.3 m above
# the soil, 7-42 deg forward of vertical. The first fit left the bucket wide open (tip 56-90 deg forward),
# 2-4.4 m beyond the rock: 4-5 s of the 8.3 s episode went into curling the bucket to a digging angle.
# The arm cylinder was lengthened (2.54-4.26 m -> 2.62-4.56 m, stroke 1.94 m, class figure ~1.9-2.0 m) so the arm
# folds in far enough to carry a rock to the paper's goal (-7.0, 1.5): with the first fit a level bucket's cavity
# centre stopped at x = -8.1 m (tests/test_excavator.py::test_goal_region_reachable_with_a_level_bucket).
# The bucket four-bar (rocker + link, lengths below) was fitted the same way (random search) for ~170 deg of
# bucket rotation; its extended length is cut at 3.64 m so the transmission angles stay >= 25 deg (the
# effective bucket lever 1/(dalpha/dq) then spans 0.18-0.64 m).
# Results (tests/test_excavator.py): reach at ground 13.43 m, max digging depth 8.71 m.

gravity: ${sim.gravity}           # m/s^2: the sim's (conf/sim/default.yaml), one value for soil, rock and machine

speed_limits: [0.3, 0.3, 0.2]     # m/s, boom, arm, bucket cylinder (paper sec. 3.5)
relief_pressure: 35.0e6           # Pa, main relief class figure (CAT 365: 35 MPa; heavy lift 37 MPa not used): the
                                  # setting, i.e. the pressure at full flow (a stalled cylinder holds it)
# Pressure override of the relief valves: (full-flow - cracking) / cracking pressure. Direct-acting relief valves
# rise ~5-15 % from cracking to their setting at rated flow (Esposito, Fluid Power with Applications, ch. 8, on
# cracking pressure vs the full-flow setting); 10 %, the middle, so they crack at 31.8 MPa. The valve's flow is linear
# over that band (rockrl.sim.excavator, "Relief valves"): a narrower band only steepens the speed-load line.
relief_override: 0.10

# Pin-to-pin cylinder lengths (m). q = length - reference_length (+ = extension); stroke limits follow as
# [retracted - reference, extended - reference]. Bores/rods: class figures for 60-70 t machines
# (two boom cylinders ~190 mm, one arm cylinder ~215 mm, one bucket cylinder ~190 mm).
cylinders:
  boom:   {retracted_length: 2.55, extended_length: 4.20, reference_length: 3.78, bore: 0.190, rod: 0.130, count: 2}
  arm:    {retracted_length: 2.62, extended_length: 4.56, reference_length: 3.94, bore: 0.215, rod: 0.150, count: 1}
  bucket: {retracted_length: 2.24, extended_length: 3.64, reference_length: 3.60, bore: 0.190, rod: 0.130, count: 1}

geometry:
  boom_foot: [-0.70, 0.85]          # base (x, z): 0.7 m ahead of the swing centre, ~2.15 m above ground
  boom_cylinder_base: [-0.76, -0.30]  # base (x, z): on the upper frame, 1.15 m below the boom foot
  boom:
    length: 7.39                    # boom foot -> arm pin, m (class: 7.0-7.8)
    cylinder_rod_pin: [3.25, 0.17]  # boom-cylinder rod eye on the boom belly
    arm_cylinder_base_pin: [4.05, 0.97]  # arm-cylinder base on the boom top, near the knee
  arm:
    length: 3.52                    # arm pin -> bucket pin, m (class: 3.3-3.9)
    cylinder_rod_pin: [-0.57, 0.95]  # arm-cylinder rod eye on the arm's rear lever (1.11 m lever)
    bucket_cylinder_base_pin: [0.38, 0.88]  # bucket-cylinder base on the arm top
    rocker_pivot: [3.14, 0.11]      # rocker (guide link) pivot on the arm, 0.38 m behind the bucket pin
  bucket_linkage:
    rocker_length: 0.89             # rocker pivot -> rocker/link/rod joint
    link_length: 0.83               # rocker/link joint -> bucket link pin
  bucket:
    tip_radius: 2.0                 # pin -> cutting-edge tip (3.8 m^3 heaped with the assets.py bucket shape)
    width: 2.0                      # internal width, m
    link_pin: [-0.04, 0.47]         # bucket link pin (behind and above the hinge pin), frame B (-0.04, -0.47)
  # Circle-intersection branches (+1/-1) that select the assembled closure of each triangle / the four-bar.
  branches: {boom: 1, arm: -1, rocker: -1, link: -1}

masses:                             # kg; cylinders and linkage parts lumped into the link that carries them
  operating_weight: 65960           # paper sec. 3.1
  boom: 6900                        # boom ~6.2 t + arm cylinder ~0.7 t (class figure ~6-7 t)
  arm: 3600                         # stick ~3.0 t + bucket cylinder, rocker and link ~0.6 t
  bucket: 3300                      # 3.8 m^3 HD bucket with teeth (assets.py steel estimate ~3.2 t)
cog:                                # centres of mass, link-local [along, height]
  boom: [3.30, 0.55]                # ~45 % along, above the chord (banana boom)
  arm: [1.20, 0.15]                 # heavy end near the arm pin (lever, cylinders)
  bucket: [0.90, 0.20]              # frame B (0.90, -0.20): steel CoG of assets.make_bucket_mesh(2.0, 2.0)

base:                               # the rest of the machine standing on its tracks
  rest_cog_x: 1.30                  # m, CoG of everything but boom/arm/bucket (upper frame + 11.5 t counterweight
                                    # behind, undercarriage at 0): puts the machine CoG near the swing centre
  ground_z: -1.30                   # track contact plane = soil surface (sim.bed.surface_z)
  track_length: 5.30                # m on the ground per track (class: 5.0-5.5)
  track_gauge: 2.75                 # m between track centrelines (class: 2.75-2.9)
  shoe_width: 0.65                  # m  -> 2 x 5.30 x 0.65 = 6.89 m^2, 94 kPa at 66 t
  subgrade_modulus: 3.0e7           # N/m^3, ground + undercarriage: medium-dense soil (Bowles: 24-80 MN/m^3
                                    # for medium sands/clays): 3 mm rest sinkage; pitch stiffness 4.8e8 N m/rad
                                    # (0.06 deg per 500 kN m) while the centre of pressure stays in the kern
                                    # (L/6), beyond it the front/rear lifts off and the tilt grows faster
  springs_along: 10                 # springs per track row along the length (2 rows per track across the shoe)
  tilt_limit: 0.30                  # rad, reported tilt saturates here; beyond the support polygon = tipping
  # Body dynamics on the track springs (heave, pitch, roll; rockrl.sim.excavator.base_state_step). Inertia about
  # the pivot from class masses: undercarriage ~25 t (5.3 m long), upper frame ~16 t, counterweight 11.5 t ~3.5 m
  # behind the swing centre, manipulator 13.8 t ~5 m ahead: I_pitch ~ 5.8e5 kg m^2 = 66 t x (3.0 m)^2, I_roll
  # ~ 1.1e5 kg m^2 = 66 t x (1.3 m)^2. Natural frequencies on the springs: pitch 29 rad/s (4.6 Hz), roll
  # 60 rad/s. Damping: modal, the same ratio for heave, pitch and roll with every spring in contact (ground and
  # undercarriage losses, a typical soil value 0.2-0.4; higher where the springs lift off).
  pitch_gyration_radius: 3.0        # m
  roll_gyration_radius: 1.3         # m
  damping_ratio: 0.3
  reference_q: [0.0, 0.0, 0.0]      # manipulator pose of the unloaded machine that defines pitch = roll = 0

# Paper appendix A: manipulator start by rock x. Row k applies for lower_edges[k] <= x < lower_edges[k-1];
# x >= lower_edges[0] takes row 0, x < lower_edges[-1] the last row. q = (boom, arm, bucket), m.
initial_configuration:
  lower_edges: [-8.0, -8.5, -9.0, -9.5, -10.0, -10.5, -11.0, -11.5]
  q:
    - [0.13, 0.24, -0.88]
    - [0.08, 0.11, -0.80]
    - [0.06, -0.03, -0.74]
    - [0.03, -0.15, -0.74]
    - [-0.01, -0.33, -0.70]
    - [-0.03, -0.39, -0.70]
    - [-0.10, -0.57, -0.70]
    - [-0.10, -0.70, -0.70]
    - [-0.16, -0.80, -0.78]
