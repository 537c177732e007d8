"""GPU-machine check used during development: World stepping + CUDA graph throughput, rock at rest, scripted baseline.

Usage (on the GPU machine): python scripts/gpu_check.py 256,2048 32   (num_envs list, scripted-baseline envs).
Superseded for throughput by `python -m rockrl.bench part=world`; kept because BENCHMARKS.md cites its first run.
"""
import json, os, sys, time
import numpy as np, torch, warp as wp
from rockrl.config import compose
from rockrl.sim.world import World
out = {}
OUT = os.environ.get("OUT", "/tmp")
def log(*a):
    print(*a, flush=True)
cfg = compose([])
for n in [int(x) for x in sys.argv[1].split(",")]:
    t0 = time.time()
    w = World(cfg, device="cuda:0", num_envs=n)
    tb = time.time() - t0
    w.q_speed_cmd.assign(np.tile(np.array([[0.0, -0.1, 0.0]], np.float32), (n, 1)))
    for _ in range(3):
        w.step()
    wp.synchronize()
    t = time.time(); k = 30
    for _ in range(k):
        w.step()
    wp.synchronize(); dt = time.time() - t
    free, total = torch.cuda.mem_get_info()
    r = dict(num_envs=n, particles_per_env=w.particles_per_env, substeps=w.substeps, build_s=tb,
             env_steps_per_s=n * k / dt, particle_updates_per_s=n * k * w.particles_per_env * w.substeps / dt,
             gpu_mem_used_gb=(total - free) / 1e9, health_nonzero=int((w.health.numpy() != 0).sum()))
    log(r); out[f"world_{n}"] = r
    del w
    torch.cuda.empty_cache()
# rock at rest at default fidelity
w = World(cfg, device="cuda:0", num_envs=8)
w.q_speed_cmd.zero_()
sp = []
for i in range(300):
    w.step(); sp.append(np.linalg.norm(w.rock_vel.numpy(), axis=1))
sp = np.array(sp)
out["rest"] = dict(mean_speed_last30=float(sp[-30:].mean()), max_speed_last30=float(sp[-30:].max()),
                   rock_z=w.rock_pos.numpy()[:, 2].tolist())
log("rest", out["rest"])
del w
# scripted baseline
from rockrl.env import make_env, ScriptedCapturePolicy
env = make_env(cfg, num_envs=int(sys.argv[2]), device="cuda:0")
pol = ScriptedCapturePolicy(env)
td = env.reset(); t = time.time()
N = env.num_envs; finished = torch.zeros(N, dtype=torch.bool, device=env.device)
succ = torch.zeros(N, device=env.device); ever = torch.zeros(N, device=env.device)
for i in range(500):
    td = pol(td); td = env.step(td); nxt = td["next"]
    d = nxt["done"].squeeze(-1) & ~finished
    succ[d] = nxt["episode", "success"].squeeze(-1)[d]; ever[d] = nxt["episode", "ever_success"].squeeze(-1)[d]
    finished |= d
    td = nxt
    if finished.all(): break
succ = succ.tolist(); ever = ever.tolist()
out["scripted"] = dict(episodes=len(succ), success=float(np.mean(succ)) if succ else None,
                       ever=float(np.mean(ever)) if ever else None, wall_s=time.time() - t,
                       phases=np.bincount(pol.phase, minlength=3).tolist())
log("scripted", out["scripted"])
json.dump(out, open(os.path.join(OUT, "gpu_check.json"), "w"), indent=1)
