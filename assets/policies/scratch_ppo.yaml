machine:
  gravity: 9.81
  speed_limits:
  - 0.3
  - 0.3
  - 0.2
  relief_pressure: 35000000.0
  relief_override: 0.1
  cylinders:
    boom:
      retracted_length: 2.55
      extended_length: 4.2
      reference_length: 3.78
      bore: 0.19
      rod: 0.13
      count: 2
    arm:
      retracted_length: 2.62
      extended_length: 4.56
      reference_length: 3.94
      bore: 0.215
      rod: 0.15
      count: 1
    bucket:
      retracted_length: 2.24
      extended_length: 3.64
      reference_length: 3.6
      bore: 0.19
      rod: 0.13
      count: 1
  geometry:
    boom_foot:
    - -0.7
    - 0.85
    boom_cylinder_base:
    - -0.76
    - -0.3
    boom:
      length: 7.39
      cylinder_rod_pin:
      - 3.25
      - 0.17
      arm_cylinder_base_pin:
      - 4.05
      - 0.97
    arm:
      length: 3.52
      cylinder_rod_pin:
      - -0.57
      - 0.95
      bucket_cylinder_base_pin:
      - 0.38
      - 0.88
      rocker_pivot:
      - 3.14
      - 0.11
    bucket_linkage:
      rocker_length: 0.89
      link_length: 0.83
    bucket:
      tip_radius: 2.0
      width: 2.0
      link_pin:
      - -0.04
      - 0.47
    branches:
      boom: 1
      arm: -1
      rocker: -1
      link: -1
  masses:
    operating_weight: 65960
    boom: 6900
    arm: 3600
    bucket: 3300
  cog:
    boom:
    - 3.3
    - 0.55
    arm:
    - 1.2
    - 0.15
    bucket:
    - 0.9
    - 0.2
  base:
    rest_cog_x: 1.3
    ground_z: -1.3
    track_length: 5.3
    track_gauge: 2.75
    shoe_width: 0.65
    subgrade_modulus: 30000000.0
    springs_along: 10
    tilt_limit: 0.3
    pitch_gyration_radius: 3.0
    roll_gyration_radius: 1.3
    damping_ratio: 0.3
    reference_q:
    - 0.0
    - 0.0
    - 0.0
  initial_configuration:
    lower_edges:
    - -8.0
    - -8.5
    - -9.0
    - -9.5
    - -10.0
    - -10.5
    - -11.0
    - -11.5
    q:
    - - 0.13
      - 0.24
      - -0.88
    - - 0.08
      - 0.11
      - -0.8
    - - 0.06
      - -0.03
      - -0.74
    - - 0.03
      - -0.15
      - -0.74
    - - -0.01
      - -0.33
      - -0.7
    - - -0.03
      - -0.39
      - -0.7
    - - -0.1
      - -0.57
      - -0.7
    - - -0.1
      - -0.7
      - -0.7
    - - -0.16
      - -0.8
      - -0.78
material:
  name: dirt
  macro:
    cohesion_pa: 2100.0
    density_kg_m3: 1474.0
    max_density_kg_m3: 2000.0
    youngs_modulus_pa: 1000000.0
    internal_friction_rad: 0.7
    dilatancy_rad: 0.23
    swell_factor: 1.1
    repose_compaction_rate: 24.0
  interface:
    steel_friction: 0.45
    rock_friction: 0.6
  particle:
    solid_fraction: 0.645
    coordination_number: 6.0
    friction: 0.6
    rolling_friction: 0.1
    restitution: 0.3
    tangential_stiffness_ratio: 0.2857
    cohesion_scale: 1.2
    stiffness_scale: 1.0
    cohesion_gap_fraction: 0.05
    ground_friction: 0.8
    ground_cohesion_scale: 1.0
    wall_friction: 0.3
    crush_overlap_fraction: 0.3
rocks:
  names:
  - rock_I
  - rock_II
  paths:
  - assets/rocks/rock_I.obj
  - assets/rocks/rock_II.obj
  clump:
    max_spheres: 48
    min_radius: 0.04
    max_radius: 0.3
    protrusion: 0.01
    surface_tolerance: 0.02
    grid_cells: 22
    surface_samples: 1500
    surface_weight: 0.5
    min_gain: 0.001
    corner_fraction: 0.2
randomization:
  name: paper
  goal_mean:
  - -7.0
  - 1.5
  goal_std: 0.1
  goal_disc_radius: 0.3
  rock_density_mean: 2000.0
  rock_density_std: 85.0
  rock_x_range:
  - -11.5
  - -8.0
  rock_y: 0.0
  drop_height: 0.5
  geometry: uniform
  random_yaw: false
  contact:
    enabled: false
    soil_friction:
    - 0.8
    - 1.2
    soil_cohesion:
    - 0.5
    - 1.5
    rock_soil_friction:
    - 0.8
    - 1.2
    rock_steel_friction:
    - 0.8
    - 1.2
task:
  name: power
  horizon: 500
  w1: 13.0
  w2: 8.0
  w3: 120000.0
  w4: 12.0
  w5: 1.0
  goal_reward: 5.0
  delta_prox: 0.2
  train_delta_prox: null
  delta_tilt: 0.1
  x_truncate: -13.0
  y_truncate: 1.0
  rock_thrown_speed: 4.0
  action_scale:
  - 0.3
  - 0.3
  - 0.2
  failure_penalty: 0.0
  goal_centre_reward: 0.0
  observation: relative
  cabin_radius: 4.0
  curriculum:
    enabled: false
    start_delta_prox: 0.6
    steps: 5000000
  energy: power
  shaping:
    enabled: true
    bucket_coef: 1.0
    goal_coef: 2.0
    gamma: null
sim:
  device: cuda:0
  num_envs: 4096
  control_hz: 60.0
  gravity: 9.81
  substeps: auto
  dt_fraction: 0.1
  contact_damping: explicit
  bed:
    x_min: -13.5
    x_max: -5.0
    y_half_width: 1.6
    depth: 0.4
    surface_z: -1.3
  particle:
    radius: 0.08
    polydispersity: 0.1
  neighbor:
    skin: 0.5
    max_neighbors: 24
    max_speed: 6.0
    check_interval: 1
    reset_share: 0.25
    grid_height: null
  blocks_per_sm: 0
  sleep:
    enabled: true
    speed: 0.01
    after: 28
  contact:
    rock_steel_friction: 0.5
    rock_ground_friction: 0.6
    rock_restitution: 0.2
    rock_rolling_friction: 0.0
    rock_soil_restitution: 0.15
    rock_stiffness: 0.0
    floor_stiffness: 200000000.0
    rock_max_speed: 30.0
    rock_bucket_margin: 0.0
    rock_substeps: 1
  cuda_graph: true
  bed_bank:
    size: 4
    settle_time: 2.0
    cache_dir: outputs/cache/beds
ppo:
  name: scratch
  hidden_sizes:
  - 128
  - 128
  activation: tanh
  gamma: 0.995
  gae_lambda: 0.95
  lr: 0.001
  lr_schedule: adaptive_kl
  entropy_coef: 0.005
  value_coef: 1.0
  max_grad_norm: 1.0
  clip_epsilon: 0.2
  epochs: 5
  minibatch_size: null
  num_minibatches: 4
  total_steps: 30000000
  steps_per_env: 24
  frames_per_batch: 98304
  normalize_advantage: true
  reward_scale: 0.1
  log_std_init: 0.0
  min_std: 0.0001
  std_mode: state
  ortho_init: true
  frame_stack: 1
  policy: mlp
  lstm_hidden_size: 256
  lstm_seq_len: 32
  clip_grad: separate
  desired_kl: 0.01
  lr_bounds:
  - 1.0e-05
  - 0.01
  clip_value: false
  stagger_episodes: true
  resume_burn_in: true
  bounds_loss_coef: 1.0
  demo_init:
    enabled: false
    num_envs: 256
    rollouts: 1
    dagger_rounds: 6
    success_only: true
    epochs: 30
    batch_size: 4096
    lr: 0.001
    log_std: -2.5
    critic: true
  guidance:
    enabled: false
    coef: 1.0
    decay_steps: 0
logger:
  name: default
  csv: true
  tensorboard: true
  trackers: []
  wandb:
    project: rockrl
    entity: null
    offline: false
  mlflow:
    tracking_uri: null
  log_interval: 1
  checkpoint_interval: 10
  checkpoint_wall_s:
  - 300
  - 600
  - 900
  - 1200
  episode_window: 100
  progress_bar: false
  plots: false
  validate_interval: 40
  validate_envs: 256
  validate_episodes: 256
  validate_seed: 1000000
realism:
  name: paper
  actuation:
    delay_steps:
    - 0
    - 0
    time_constant:
    - 0.0
    - 0.0
  observation:
    noise_std: 0.0
    rock_noise_std: 0.0
    rock_dropout: 0.0
  hydraulics:
    enabled: false
    max_flow_lpm: 860.0
    max_power_kw: 320.0
    pump_efficiency: 0.85
seed: 0
device: cuda:0
resume: null
overwrite: false
init_from: null
checkpoint: null
episodes: 200
baseline: false
policy_action: mean
video: false
env_factory: rockrl.task.env:make_env
baseline_policy: rockrl.task.scripted:EarlyCurlCapturePolicy
teacher_policy: rockrl.task.scripted:MemorylessCapturePolicy
by_device:
  cuda:
    num_envs: 4096
    episodes: 200
  cpu:
    num_envs: 4
    episodes: 4
distributed:
  enabled: false
  nproc: null
  backend: auto
  master_port: null
scenario:
  name: training
  mode: policy
  members: []
