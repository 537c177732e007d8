# sim2real plus the flow- and power-limited pump (rockrl/task/realism.py PumpLimit): a real machine cannot run all
# three cylinders at full speed at once (~2000 L/min demanded vs ~860 L/min) nor at full speed under high load.
defaults:
  - sim2real
  - _self_
name: sim2real_hydraulics
hydraulics:
  enabled: true
