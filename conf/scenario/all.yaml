# @package _global_
# Evaluate only: `scenario=all` evaluates each member in turn (each recomposed with +scenario=<member>).
scenario:
  name: all
  mode: policy
  members: [training, unseen_rocks, sand]
