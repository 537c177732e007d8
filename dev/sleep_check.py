"""Sleeping grains (sim.sleep) in scripted episodes (CPU, default fidelity unless overridden): the same episodes
with sleep off and on, stepped in lockstep in one process (off, on, off, on, ...), so that a drift of this machine's
speed weighs on both alike. Prints, per mode: the world's step time, the share of grains asleep (mean, min, max
over the control steps) and of warps of 32 consecutive grains all asleep (what a GPU can skip), success at the
first done, the rock's final position and the mean |cylinder force| (kN) per joint; then the largest difference of
the rock trajectory between the modes.

    PYTHONPATH=. python dev/sleep_check.py [scenario] [steps] [overrides ...]
    PYTHONPATH=. python dev/sleep_check.py sand 500 sim.sleep.speed=0.03
"""
import sys
import time

import numpy as np
from torchrl.envs.utils import step_mdp

from rockrl.config import compose
from rockrl.learn.demos import controller_for
from rockrl.task.env import make_env

scen = sys.argv[1] if len(sys.argv) > 1 else "training"
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 500
extra = sys.argv[3:] + ([f"+scenario={scen}"] if scen != "training" else [])


class Run:
    def __init__(self, sleep: str):
        cfg = compose([f"sim.sleep.enabled={sleep}", *extra])
        self.env = make_env(cfg, num_envs=2, device="cpu")
        self.ctrl = controller_for(self.env, cfg)
        self.world = self.env.world
        self.world_s = 0.0
        step = self.world.step

        def timed_step():  # the world's own time (soil, rock, machine), not the env's
            t = time.perf_counter()
            step()
            self.world_s += time.perf_counter() - t

        self.world.step = timed_step
        self.env.set_seed(0)
        self.td = self.env.reset()
        self.share, self.warp_share, self.rock, self.force, self.success = [], [], [], [], None

    def step(self):
        out = self.env.step(self.ctrl(self.td))
        self.share.append(self.world.soil.sleeping_share())
        self.warp_share.append(self.world.soil.sleeping_warp_share())
        self.rock.append(self.world.rock_pos.numpy().copy())
        self.force.append(np.abs(self.world.cylinder_force_kN.numpy()))
        if self.success is None and bool(out["next", "done"].any()):
            self.success = out["next", "episode", "success"].numpy().ravel().tolist()
        self.td = step_mdp(out)


runs = {"off": Run("false"), "on": Run("true")}
for k in range(steps):
    for r in runs.values():
        r.step()
for name, r in runs.items():
    share = np.array(r.share)
    print(f"sleep {name}: {steps} steps, world.step {r.world_s:.1f} s; asleep share mean {share.mean():.3f} min "
          f"{share.min():.3f} max {share.max():.3f}; warps of 32 all asleep, mean {np.mean(r.warp_share):.3f}; "
          f"success at first done {r.success}; final rock "
          f"{np.round(r.rock[-1], 3).tolist()}; mean |cylinder force| kN {np.round(np.mean(r.force, axis=(0, 1)), 1).tolist()}")
on, off = runs["on"], runs["off"]
d = np.linalg.norm(np.array(on.rock) - np.array(off.rock), axis=-1)
print(f"world.step time on / off: {on.world_s / off.world_s:.2f}; rock trajectory difference: max {d.max():.3f} m, "
      f"final {np.round(d[-1], 3).tolist()} m; force difference of the means "
      f"{np.round((np.array(on.force) - np.array(off.force)).mean(axis=(0, 1)), 1).tolist()} kN")
