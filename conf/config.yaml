# rockrl top-level config (Hydra 1.3). Compose with `python -m rockrl.train [overrides]` or
# rockrl.config.compose([...]). Evaluation scenarios are global overlays appended with
# `+scenario=training|unseen_rocks|sand|human` (evaluate also accepts `scenario=all`).
defaults:
  - machine: cat365          # CAT 365-class excavator: linkage, strokes, speed/force limits, start table
  - material: dirt           # soil preset (paper appendix A); sand = appendix B
  - rocks: train             # rock geometries sampled uniformly (train = I/II, unseen = III/IV)
  - randomization: paper     # per-episode randomisation (paper table "Randomized parameters")
  - task: paper              # reward weights, goal/tilt thresholds, truncation, horizon
  - sim: default             # DEM fidelity (ci = small, for tests and smoke runs)
  - ppo: paper               # the paper's PPO table (gpu = tuned for thousands of envs)
  - logger: default          # csv + tensorboard, checkpoint interval
  - realism: paper           # paper = exact; sim2real = actuation delay/lag, sensor noise, rock estimate
  - override hydra/job_logging: rockrl   # <run dir>/train.log (evaluate.log, ...) holds what the console showed
  - _self_

seed: 0                # seeds torch/numpy/python RNGs and the env
device: auto           # auto | cpu | cuda | cuda:N ; wins over sim.device when not auto
resume: null           # train: a previous run dir; continues from <dir>/checkpoints/last.pt
overwrite: false       # train: start over in a run dir that holds another run's checkpoint (else refused)
init_from: null        # train: a checkpoint (.pt or run dir) whose policy/value weights start a new run (fine-tuning;
                       # fresh optimizer, counters and lr schedule; the run's own config, not the checkpoint's)
checkpoint: null       # evaluate: path to a checkpoint (.pt) written by rockrl.train
episodes: null         # evaluate: episodes per scenario; null = by_device.<cuda|cpu>.episodes
baseline: false        # evaluate: also run the scripted controller (baseline_policy) for comparison
policy_action: mean    # evaluate: the policy's action, mean (the Gaussian's mean, clipped: the deployed controller) or
                       # sample (drawn at the learned std, as in training: a diagnostic of the gap between the two)
video: false           # evaluate: also save videos/<scenario>.mp4 and .gif of one episode (rockrl.viz.render)
env_factory: rockrl.task.env:make_env                       # "module:callable", called as f(cfg) -> EnvBase
baseline_policy: rockrl.task.scripted:EarlyCurlCapturePolicy  # "module:callable", called as f(env) -> policy: the scripted controller, curling early (RESULTS.md)
# train: the controller that demonstrates (ppo.demo_init) and labels the policy's states (ppo.guidance, DAgger); null =
# baseline_policy. The early-curl strategy with its phase read from the observation alone (RESULTS.md)
teacher_policy: rockrl.task.scripted:MemorylessCapturePolicy
# What null means in sim.num_envs and episodes, by the device the run resolves to (rockrl.config.resolve_runtime)
by_device:
  cuda:
    num_envs: 4096     # envs of one World
    episodes: 200      # evaluate: the full table (>= 200 episodes per scenario)
  cpu:
    num_envs: 4
    episodes: 4        # evaluate: a quick look (~1 min per scenario at default fidelity); pass episodes=N

# Multi-GPU training (rockrl.train): one process per GPU, each with its own World of sim.num_envs envs and
# its own collector; PPO gradients averaged over ranks every minibatch (NCCL on CUDA, gloo on CPU); rank 0
# writes the logs and checkpoint. `distributed=true` is short for distributed.enabled=true; torchrun
# (`torchrun --nproc_per_node=K -m rockrl.train ...`) needs no key. ppo.total_steps counts all ranks.
distributed:
  enabled: false       # true: spawn nproc processes (not needed under torchrun)
  nproc: null          # processes; null = number of visible CUDA devices (on CPU set it, e.g. 2)
  backend: auto        # auto (nccl on cuda, gloo on cpu) | nccl | gloo
  master_port: null    # rendezvous TCP port on localhost for the spawned group; null = a free one

# The training condition is the base config; overlays in conf/scenario/ replace this block.
scenario:
  name: training
  mode: policy         # policy | human (human: episodes recorded by python -m rockrl.teleop)
  members: []          # only for scenario=all: the scenarios evaluated one after another
