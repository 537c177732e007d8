# @package _global_
# Scenario III: unseen material (sand, paper appendix B), training rocks. +scenario=sand
defaults:
  - override /material: sand
  - override /rocks: train
scenario:
  name: sand
  mode: policy
  members: []
