# Benchmarks: `python -m rockrl.bench [part=soil|world|soak] [key=value ...] [group overrides]` (rockrl/bench.py).
# Config of the bench entry point only. The groups of conf/config.yaml compose here too, so `sim=ci`,
# `material=sand` and dotted overrides (`sim.neighbor.skin=0.4`) work as for rockrl.train; the world and soak
# parts forward every override that is not a bench key to the world's config. Lists are Hydra lists:
# `'num_envs=[256,1024,4096]'`, `'drivers=[uniform,bang_bang]'` (not a sweep; quote them in the shell).
defaults:
  - machine: cat365
  - material: dirt
  - rocks: train
  - randomization: paper
  - task: paper
  - sim: default
  - ppo: paper
  - logger: default
  - realism: paper
  - override hydra/job_logging: disabled    # writes nothing unless out=FILE
  - override hydra/hydra_logging: disabled
  - _self_

part: soil             # soil (DEM throughput vs a naive kernel) | world (whole World, train) | soak (faults)
device: auto           # auto | cpu | cuda | cuda:N
num_envs: null         # soil/soak: one count; world: a list [256,1024] (null: by_part below; soak: conf/config.yaml's by_device)
substeps: 50           # soil: substeps per timed run
repeats: null          # timed runs, median (null: by_part)
naive: true            # soil/world: also the naive all-pairs kernel and the ratio
steps: null            # world: control steps per timed run; soak: control steps per env (null: by_part)
train: true            # world: rockrl.train's steps/s with the PPO update
train_iters: 2         # world: training iterations of 32 steps per env (>= 2, the first not timed)
profile: true          # world: GPU memory and kernel shares (CUDA only)
policy: null           # world: a checkpoint: train from its weights; with policy_steps its env-steps/s acting
policy_steps: 0        # world: control steps of the policy acting (0: skip)
drivers: null          # soak: a list of uniform | bang_bang | policy (null: all three)
env_steps: null        # soak: env steps over all envs per driver (instead of steps)
switch_prob: 0.05      # soak: bang-bang flip probability per step
seed: 0                # soak: seeds the drivers and the env
out: null              # FILE.json: the report
# What a null above means, per part (soil's num_envs per device kind)
by_part:
  soil: {num_envs: {cpu: 2, cuda: 4096}, repeats: 5}
  world: {num_envs: [2], repeats: 3, steps: 30}
  soak: {steps: 100}

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
