# @package _global_
# Scenario II: unseen rock geometries (III/IV), otherwise training conditions. +scenario=unseen_rocks
defaults:
  - override /material: dirt
  - override /rocks: unseen
scenario:
  name: unseen_rocks
  mode: policy
  members: []
