# Small fidelity for CPU tests and smoke runs: coarse particles, short bed, few envs.
defaults:
  - default
  - _self_
num_envs: 2
particle:
  radius: 0.14
bed_bank:
  size: 1
  settle_time: 1.0
