"""Sleeping grains (sim.sleep) in scripted episodes (CPU, default fidelity unless overridden): the same episodes
with sleep off and on. Prints, per mode: wall time (all, and the world's step alone), the share of grains asleep (mean, min, over the
control steps), success, the rock's final position and the mean |cylinder force| (kN) per joint, and the largest
difference of the rock trajectory between the modes.

    PYTHONPATH=. python scripts/sleep_check.py [scenario] [steps] [overrides ...]
    PYTHONPATH=. python scripts/sleep_check.py sand 500 sim.sleep.speed=0.003
"""
import sys
import time

import numpy as np
from torchrl.envs.utils import step_mdp

from rockrl.config import compose
from rockrl.demos import controller_for
from rockrl.env import make_env

scen = sys.argv[1] if len(sys.argv) > 1 else "training"
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 500
extra = sys.argv[3:] + ([f"+scenario={scen}"] if scen != "training" else [])
runs = {}
for mode in ("false", "true"):
    cfg = compose([f"sim.sleep.enabled={mode}", *extra])
    env = make_env(cfg, num_envs=2, device="cpu")
    ctrl = controller_for(env, cfg)
    soil = env.world.soil
    world_s = [0.0]
    world_step = env.world.step

    def timed_step(step=world_step, acc=world_s):  # the world's own time (soil, rock, machine), not the env's
        t = time.perf_counter()
        step()
        acc[0] += time.perf_counter() - t

    env.world.step = timed_step
    env.set_seed(0)
    td = env.reset()
    share, rock, force, success = [], [], [], None
    t0 = time.time()
    for k in range(steps):
        td = ctrl(td)
        out = env.step(td)
        share.append(soil.sleeping_share())
        rock.append(env.world.rock_pos.numpy().copy())
        force.append(np.abs(env.world.cylinder_force_kN.numpy()))
        if success is None and bool(out["next", "done"].any()):
            success = out["next", "episode", "success"].numpy().ravel().tolist()
        td = step_mdp(out)
    wall = time.time() - t0
    share = np.array(share)
    runs[mode] = dict(rock=np.array(rock), force=np.array(force))
    print(f"sleep={mode}: {steps} steps in {wall:.0f} s (world.step {world_s[0]:.1f} s); asleep share mean {share.mean():.3f} min {share.min():.3f} "
          f"max {share.max():.3f}; success at first done {success}; final rock {np.round(rock[-1], 3).tolist()}; "
          f"mean |cylinder force| kN {np.round(np.array(force).mean(axis=(0, 1)), 1).tolist()}", flush=True)
d = np.linalg.norm(runs["true"]["rock"] - runs["false"]["rock"], axis=-1)
print(f"rock trajectory difference (sleep on - off): max {d.max():.3f} m, final {np.round(d[-1], 3).tolist()} m; "
      f"force difference of the means {np.round((runs['true']['force'] - runs['false']['force']).mean(axis=(0, 1)), 1).tolist()} kN")
