# Faster fidelity: the default soil at twice the time step, with the linearly implicit contact dashpots that make
# that step stable (rockrl.sim.contact, docs/implicit_damping.md) and the rock sub-stepped to the default's own
# step. 14 soil substeps per 60 Hz control step instead of 28. A fidelity trade, measured (docs/implicit_damping.md):
# - passes: the dirt and sand calibrations (size=small: dirt 0.709 rad / 2232 Pa / 1485 kg/m^3, the 0.4 m cut
#   stands; sand 0.697 rad / -237 Pa), a settled bed at rest, the rock resting in a tilted bucket;
# - worse (4 physics tests fail with it as the default): one binary collision's restitution is 0.325 for 0.30 and
#   spreads -35 %..+27 % over its contact phases (default -21..+9 %); the 4-specimen CI shear rig reads dirt
#   cohesion high on some seeds (3884 Pa on seed 0); the bucket pressed into the ground reaches 0.84 of the boom's
#   pull limit in its step mean (bound 0.9); and dirt's angle of repose rises to 0.66-0.73 rad (default 0.605).
defaults:
  - default
  - _self_
dt_fraction: 0.2
contact_damping: implicit
contact:
  rock_substeps: 2
