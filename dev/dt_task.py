"""Task-level check of a DEM time step: the scripted controller at sim=default on CPU (docs/dt_study.md).

    PYTHONPATH=. python dev/dt_task.py --fraction 0.1 [--episodes 8] [--envs 4] [--seed 0] [--out f.json]

Runs rockrl.evaluate.run_episodes with the scripted baseline (ScriptedCapturePolicy) on 4 envs, 8 episodes
(2 per env), the same seed for every dt_fraction; reports success, the mean / max peak cylinder force ratio
(force / relief capacity) and the largest soil-soil or soil-bottom overlap seen (sampled every 10 control steps,
as a fraction of the mean radius), plus wall time and env-steps/s. Beds are built (and cached) for the
dt on first use.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from rockrl.config import compose
from rockrl.task.env import make_env
from rockrl.task.scripted import ScriptedCapturePolicy
from rockrl.evaluate import run_episodes, summarise


def max_overlap(dem) -> float:
    """Vectorised max overlap (m) of soil-soil contacts in the lists and of the bed bottom."""
    pos = dem.pos.numpy().astype(np.float64)
    rad = dem.radius.numpy().astype(np.float64)
    idx, cnt = dem.nbr_index.numpy(), dem.nbr_count.numpy()
    k = np.arange(idx.shape[0])[:, None]
    valid = k < cnt[None, :]
    j = np.where(valid, idx, 0)
    d = np.linalg.norm(pos[j] - pos[None, :, :], axis=2) - rad[j] - rad[None, :]
    ov = np.where(valid, -d, 0.0).max(initial=0.0)
    ov_bottom = (rad - (pos[:, 2] - dem.z_bottom)).max(initial=0.0)
    return float(max(ov, ov_bottom, 0.0))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--fraction", type=float, required=True)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--material", default="dirt")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    cfg = compose(["sim=default", f"sim.dt_fraction={a.fraction}", f"sim.num_envs={a.envs}", "device=cpu",
                   f"material={a.material}", f"seed={a.seed}"])
    t0 = time.time()
    env = make_env(cfg, num_envs=a.envs, device="cpu")
    t_build = time.time() - t0
    torch.manual_seed(a.seed)
    env.set_seed(a.seed)
    pol = ScriptedCapturePolicy(env)
    world = env.world
    dem = world.soil
    state = {"steps": 0, "ov": 0.0}

    def policy(td):
        state["steps"] += 1
        if state["steps"] % 10 == 0:
            state["ov"] = max(state["ov"], max_overlap(dem))
        return pol(td)

    policy.reset = pol.reset  # the stateful controller restarts per env
    t1 = time.time()
    rows, _ = run_episodes(env, policy, a.episodes, cfg.task, 1.0 / float(cfg.sim.control_hz))
    wall = time.time() - t1
    s = summarise(rows)
    out = {"dt_fraction": a.fraction, "material": a.material, "substeps": world.substeps, "dt_s": world.dt,
           "episodes": s["episodes"], "successes": s["successes"], "success_rate": s["success_rate"],
           "success_ci95": s["success_ci95"], "reward_mean": s["reward_mean"],
           "max_force_ratio_mean": s["max_force_ratio_mean"], "max_force_ratio_max": s["max_force_ratio_max"],
           "max_tilt_max": s["max_tilt_max"], "rock_thrown_rate": s["rock_thrown_rate"],
           "sim_fault": float(np.nansum([r.get("sim_fault", 0.0) for r in rows])),
           "max_overlap_over_radius": state["ov"] / float(cfg.sim.particle.radius),
           "control_steps": state["steps"], "wall_s": wall, "env_build_s": t_build,
           "env_steps_per_s": state["steps"] * a.envs / wall,
           "per_episode_success": [r.get("success") for r in rows]}
    print(json.dumps(out))
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
