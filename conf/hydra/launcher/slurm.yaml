# SLURM launcher for sweeps that outgrow one machine (hydra-submitit-launcher).
# Install:  pip install -e '.[slurm]'        (extra: slurm = ["hydra-submitit-launcher>=1.2"])
# Use:      python -m rockrl.train -m hydra/launcher=slurm seed=0,1,2 +scenario=training,sand \
#               hydra.launcher.partition=gpu hydra.launcher.timeout_min=120
# Each sweep job is one SLURM job with one GPU; logs land in the sweep dir under .submitit/.
# Check a sweep locally first with the same plugin: hydra/launcher=submitit_local (jobs run as local
# subprocesses through submitit; verified with hydra-submitit-launcher 1.2.0 / submitit 1.5.4).
# Every key below is a field of the plugin's `submitit_slurm` config and can be overridden on the
# command line as hydra.launcher.<key>=...
defaults:
  - submitit_slurm
  - _self_
timeout_min: 120          # wall time per job, minutes (a 15M-step gpu-preset run is well under this)
nodes: 1
tasks_per_node: 1
gpus_per_node: 1          # one env batch + learner per GPU
cpus_per_task: 8          # collector/learner threads; the sim runs on the GPU
mem_gb: 32
partition: null           # your cluster's GPU partition
account: null
qos: null
constraint: null
array_parallelism: 64     # max jobs of the sweep running at once
setup: []                 # shell lines run before the job, e.g. ["module load cuda/12.4"]
