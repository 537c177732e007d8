"""Closed-loop success of the cloned controller: ``python scripts/clone_check.py <envs> <dagger rounds> [overrides]``.

Runs the warm start of rockrl.train (rockrl.demos.warm_start: clone the scripted controller from one rollout of
<envs> envs, then <dagger rounds> DAgger rounds) and evaluates the cloned policy deterministically on <envs> new
episodes (other seeds). Default overrides: sim=ci on the CPU; pass e.g. ``sim=default device=cuda:0``.
"""

import sys
import time

import torch

from rockrl import demos
from rockrl import ppo as P
from rockrl.config import compose, resolve_runtime
from rockrl.env import make_env
from rockrl.evaluate import run_episodes, summarise


def main(argv):
    n, rounds = int(argv[0]), int(argv[1])
    cfg = resolve_runtime(compose(["sim=ci", "device=cpu", "ppo=gpu", *argv[2:], f"sim.num_envs={n}",
                                   f"ppo.demo_init.num_envs={n}", f"ppo.demo_init.dagger_rounds={rounds}"]))
    torch.manual_seed(int(cfg.seed))
    actor, critic = P.make_actor(17, 3, cfg.ppo, cfg.device), P.make_critic(17, cfg.ppo, cfg.device)
    t0 = time.perf_counter()
    stats = demos.warm_start(actor, critic, cfg, make_env, cfg.device)
    env = P.clip_env_actions(make_env(cfg))
    env.set_seed(int(cfg.seed) + 123)
    rows, _ = run_episodes(env, actor, n, cfg.task, 1.0 / float(cfg.sim.control_hz))
    s = summarise(rows)
    print(f"controller {stats['demo_success_rate']:.2f} | DAgger rounds (policy success) "
          f"{[round(r['policy_success_rate'], 2) for r in stats['dagger_rounds']]} | cloned policy on {s['episodes']} "
          f"new episodes: success {s['success_rate']:.2f}, return {s['reward_mean']:.0f} | {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
