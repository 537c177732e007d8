# @package _global_
# Scenario I: training conditions (dirt, rocks I/II, paper randomisation). Append: +scenario=training
defaults:
  - override /material: dirt
  - override /rocks: train
scenario:
  name: training
  mode: policy
  members: []
