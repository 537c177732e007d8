# @package _global_
# Scenario IV: a human operator under training conditions (the teleop feature reads scenario.mode).
defaults:
  - override /material: dirt
  - override /rocks: train
scenario:
  name: human
  mode: human
  members: []
