"""Closed-loop success of the cloned controller:
``python dev/clone_check.py <envs> <dagger rounds> [log_std=a,b,...] [overrides]``.

Runs the warm start of rockrl.train (rockrl.learn.demos.warm_start: clone the scripted controller from one rollout of
<envs> envs, then <dagger rounds> DAgger rounds) and evaluates the cloned policy on <envs> new episodes (other
seeds): deterministically (the Gaussian's mean, as rockrl.evaluate), and, for each log_std given, sampling the
Gaussian with that log-std (as PPO explores). Default overrides: sim=ci on the CPU; pass e.g.
``sim=default device=cuda:0``.
"""

import sys
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl.learn import demos
from rockrl import evaluate as E
from rockrl.learn import ppo as P
from rockrl.config import compose, resolve_runtime
from rockrl.task.env import make_env


def episodes(env, actor, cfg, sampled: bool) -> dict:
    """rockrl.evaluate.run_episodes (deterministic), or the same with actions sampled from the Gaussian."""
    env.set_seed(int(cfg.seed) + 123)
    orig = E.set_exploration_type
    if sampled:
        E.set_exploration_type = lambda _t: set_exploration_type(ExplorationType.RANDOM)
    try:
        rows, _ = E.run_episodes(env, actor, int(cfg.sim.num_envs), cfg.task, 1.0 / float(cfg.sim.control_hz))
    finally:
        E.set_exploration_type = orig
    return E.summarise(rows)


def main(argv):
    n, rounds = int(argv[0]), int(argv[1])
    stds = [float(x) for a in argv[2:] if a.startswith("log_std=") for x in a.split("=", 1)[1].split(",")]
    overrides = [a for a in argv[2:] if not a.startswith("log_std=")]
    cfg = resolve_runtime(compose(["sim=ci", "device=cpu", "ppo=gpu", *overrides, f"sim.num_envs={n}",
                                   f"ppo.demo_init.num_envs={n}", f"ppo.demo_init.dagger_rounds={rounds}"]))
    torch.manual_seed(int(cfg.seed))
    actor, critic = P.make_actor(17, 3, cfg.ppo, cfg.device), P.make_critic(17, cfg.ppo, cfg.device)
    t0 = time.perf_counter()
    stats = demos.warm_start(actor, critic, cfg, make_env, cfg.device)
    print(f"controller {stats['demo_success_rate']:.2f} | DAgger rounds (policy success) "
          f"{[round(r['policy_success_rate'], 2) for r in stats['dagger_rounds']]} | {time.perf_counter() - t0:.0f} s")
    env = P.clip_env_actions(make_env(cfg))
    for log_std in [None, *stds]:
        if log_std is not None:
            P.set_log_std(actor, log_std)
        s = episodes(env, actor, cfg, sampled=log_std is not None)
        how = "deterministic" if log_std is None else f"sampled, log_std {log_std:g}"
        print(f"cloned policy, {how}: success {s['success_rate']:.2f} on {s['episodes']} new episodes "
              f"(ever {s['ever_success_rate']:.2f}), return {s['reward_mean']:.0f}")


if __name__ == "__main__":
    main(sys.argv[1:])
