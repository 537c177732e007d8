"""Disentangle dt from bed: tests/test_world.py::test_rock_comes_to_rest_on_the_soil at sim=ci with a given
dt_fraction (which also picks the bed bank, settled at that dt) and substep count.

    PYTHONPATH=. python dev/dt_rock_rest.py 0.1:16 0.1:11 0.15:16 0.15:11 ...
"""
import json
import sys

import numpy as np

from rockrl.config import compose
from rockrl.sim.world import World

for arg in sys.argv[1:]:
    f, n = arg.split(":")
    w = World(compose(["sim=ci", f"sim.dt_fraction={f}", f"sim.substeps={n}"]), device="cpu", num_envs=1)
    w.reset_all_default(rock_x=-9.5)
    pos, speed = [], []
    for _ in range(300):
        w.step()
        pos.append(w.rock_pos.numpy()[0].astype(float))
        speed.append(float(np.linalg.norm(w.rock_vel.numpy()[0])))
    pos, speed = np.array(pos), np.array(speed)
    print(json.dumps({"bed_dt_fraction": float(f), "substeps": int(n), "dt_s": w.dt,
                      "dt_over_tc": w.dt / w.material.contact_time,
                      "speed_last_0.5s": float(speed[-30:].mean()),
                      "creep_last_1s_m": float(np.linalg.norm(pos[-1] - pos[-60])),
                      "passes": bool(speed[-30:].mean() < 0.05 and np.linalg.norm(pos[-1] - pos[-60]) < 0.02)}),
          flush=True)
