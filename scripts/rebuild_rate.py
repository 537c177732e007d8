"""How often an env's lists are due under sim.neighbor.rebuild=adaptive in scripted episodes (CPU, default
fidelity): the share of (env, check) pairs that rebuild, against the fixed schedule's 1/rebuild_interval.

    PYTHONPATH=. python scripts/rebuild_rate.py [scenario] [steps] [overrides ...]
    PYTHONPATH=. python scripts/rebuild_rate.py training 500 sim.neighbor.check_interval=2
"""
import sys, time
from rockrl.config import compose
from rockrl.task.env import make_env
from rockrl.learn.demos import controller_for
from rockrl.sim.dem import SoilDEM
from torchrl.envs.utils import step_mdp

scen = sys.argv[1] if len(sys.argv) > 1 else "training"
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 500
over = ["sim.neighbor.rebuild=adaptive"] + sys.argv[3:] + ([f"+scenario={scen}"] if scen != "training" else [])
cfg = compose(over)
env = make_env(cfg, num_envs=2, device="cpu")
ctrl = controller_for(env, cfg)
stats = {"checks": 0, "due": 0}
orig = SoilDEM.rebuild_neighbors

def counting(self, only_due=False):
    if only_due:
        due = self.rebuild_due.numpy()
        stats["checks"] += len(due)
        stats["due"] += int(due.sum())
    return orig(self, only_due)

SoilDEM.rebuild_neighbors = counting
env.set_seed(0)
td = env.reset()
t0 = time.time()
for k in range(steps):
    td = ctrl(td)
    td = step_mdp(env.step(td))
soil = env.world.soil
print(scen, "steps", steps, "checks", stats["checks"], "due", stats["due"], "share", stats["due"] / max(1, stats["checks"]),
      "fixed share", 1.0 / soil.rebuild_interval, "skin violations", soil.skin_violation_count.numpy().tolist(),
      "trigger m", soil.rebuild_trigger, f"{time.time() - t0:.0f} s")
