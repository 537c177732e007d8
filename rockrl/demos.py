"""Warm start from demonstrations (beyond the paper): behaviour cloning of the scripted controller.

PPO from a random Gaussian policy spends most of the paper's 15M env steps discovering the capture motion
(approach beyond the rock, dig under it, curl, lift). The scripted controller (``cfg.baseline_policy``,
rockrl.scripted) already solves most episodes, so with ``ppo.demo_init.enabled`` training starts from it:

1. roll the controller in an env of its own (``demo_init.num_envs`` envs, the training config otherwise:
   same scenario, randomisation, fidelity) for ``demo_init.rollouts`` x task.horizon steps;
2. fit the actor's mean to its actions (MSE on the clipped [-1, 1] actions), on the episodes that ended in
   success when ``success_only`` (filtered behaviour cloning; all episodes if none succeeded), and set the
   state-independent log-std to ``demo_init.log_std`` (small: PPO explores around the cloned motion);
3. fit the critic to the discounted returns of the controller's complete episodes (rewards scaled by
   ppo.reward_scale, as PPO sees them), so the first PPO advantages are not those of a random critic.

Only the memoryless MLP policy is supported (``ppo.policy=mlp``, ``ppo.frame_stack=1``): the controller
reads the paper's 17-d observation, the cloned network sees the same.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale

from rockrl import ppo as P
from rockrl.cfgutil import cfg_get
from rockrl.config import load_callable
from rockrl.errors import require


def demo_config(cfg: DictConfig) -> DictConfig:
    """The training config with the demonstration env's size (ppo.demo_init.num_envs)."""
    demo = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    with open_dict(demo):
        demo.sim.num_envs = int(cfg.ppo.demo_init.num_envs)
    return demo


def collect_demonstrations(cfg: DictConfig, make_env, make_controller=None) -> TensorDict:
    """Roll the scripted controller for demo_init.rollouts x task.horizon steps in an env of
    demo_init.num_envs envs; returns the rollout [num_envs, T] (observation, action, next: reward, done,
    episode info). The env is closed afterwards."""
    di = cfg.ppo.demo_init
    env = make_env(demo_config(cfg))
    try:
        env.set_seed(int(cfg.seed) + 7_919)  # episodes distinct from the training env's first ones
        controller = (make_controller or load_callable(cfg.baseline_policy, "baseline_policy"))(env)
        steps = int(di.rollouts) * int(cfg.task.horizon)
        with torch.no_grad():
            data = env.rollout(max_steps=steps, policy=controller, break_when_any_done=False, auto_reset=True)
    finally:
        env.close()
    return data


def episode_segments(done: np.ndarray) -> list[tuple[int, int, int]]:
    """(env, first step, last step) of every COMPLETE episode in a [N, T] done array (an episode ends at a
    step whose done is set; steps after an env's last done belong to an unfinished episode)."""
    out = []
    for e in range(done.shape[0]):
        start = 0
        for t in np.flatnonzero(done[e]):
            out.append((e, start, int(t)))
            start = int(t) + 1
    return out


def discounted_returns(reward: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1} over one episode (G after its last step = 0)."""
    g = np.zeros_like(reward, dtype=np.float64)
    acc = 0.0
    for t in range(len(reward) - 1, -1, -1):
        acc = float(reward[t]) + gamma * acc
        g[t] = acc
    return g


def demonstration_dataset(data: TensorDict, gamma: float, reward_scale: float, success_only: bool) -> dict:
    """Flatten a demo rollout into the BC set (obs, action) and the critic set (obs, return).

    Returns numpy arrays plus counts: episodes, successes, bc_from_successes (False when no episode succeeded
    and all complete episodes were cloned)."""
    obs = data.get("observation").float().cpu().numpy()
    act = data.get("action").float().clamp(-1.0, 1.0).cpu().numpy()
    nxt = data.get("next")
    reward = nxt.get("reward").float().reshape(obs.shape[:2]).cpu().numpy() * reward_scale
    done = nxt.get("done").reshape(obs.shape[:2]).cpu().numpy().astype(bool)
    success = nxt.get(("episode", "success")).reshape(obs.shape[:2]).cpu().numpy().astype(bool)
    segments = episode_segments(done)
    require(len(segments) > 0, "ppo.demo_init.rollouts", "no demonstration episode finished (raise rollouts)")
    won = [s for s in segments if success[s[0], s[2]]]
    clone = won if (success_only and won) else segments
    bc_obs = np.concatenate([obs[e, a:b + 1] for e, a, b in clone])
    bc_act = np.concatenate([act[e, a:b + 1] for e, a, b in clone])
    v_obs = np.concatenate([obs[e, a:b + 1] for e, a, b in segments])
    v_ret = np.concatenate([discounted_returns(reward[e, a:b + 1], gamma) for e, a, b in segments])
    return {"bc_obs": bc_obs, "bc_act": bc_act, "value_obs": v_obs, "value_return": v_ret.astype(np.float32),
            "episodes": len(segments), "successes": len(won), "bc_from_successes": bool(success_only and won)}


def _minibatches(n: int, batch: int, epochs: int, gen: torch.Generator):
    for _ in range(epochs):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, batch):
            yield perm[i:i + batch]


def fit_actor(actor, obs: torch.Tensor, action: torch.Tensor, in_key: str, epochs: int, batch: int, lr: float,
              log_std: float, gen: torch.Generator) -> float:
    """MSE regression of the actor's mean on ``action``; sets the log-std; returns the final-epoch MSE."""
    params = [p for n, p in actor.named_parameters() if "state_independent_scale" not in n]
    opt = torch.optim.Adam(params, lr=lr)
    n = obs.shape[0]
    per_epoch = max(1, -(-n // batch))
    losses = []
    for idx in _minibatches(n, batch, epochs, gen):
        loc = actor(TensorDict({in_key: obs[idx]}, batch_size=[len(idx)]))["loc"]  # the Gaussian's mean
        loss = ((loc - action[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    for m in actor.modules():
        if isinstance(m, AddStateIndependentNormalScale):
            with torch.no_grad():
                m.state_independent_scale.fill_(float(log_std))
    return float(np.mean(losses[-per_epoch:]))


def fit_critic(critic, obs: torch.Tensor, ret: torch.Tensor, in_key: str, epochs: int, batch: int, lr: float,
               gen: torch.Generator) -> float:
    """MSE regression of the critic on the discounted returns; returns the explained variance after fitting."""
    opt = torch.optim.Adam(critic.parameters(), lr=lr)
    for idx in _minibatches(obs.shape[0], batch, epochs, gen):
        v = critic(TensorDict({in_key: obs[idx]}, batch_size=[len(idx)]))["state_value"].reshape(-1)
        loss = ((v - ret[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        v = critic(TensorDict({in_key: obs}, batch_size=[obs.shape[0]]))["state_value"].reshape(-1)
        return float(1.0 - torch.var(ret - v) / torch.var(ret).clamp_min(1e-12))


def warm_start(actor, critic, cfg: DictConfig, make_env, device, make_controller=None) -> dict:
    """Collect demonstrations and clone them into ``actor`` (and ``critic``); returns the stats it printed."""
    ppo = cfg.ppo
    di = ppo.demo_init
    require(P.policy_in_key(ppo) == P.OBS_KEY and not P.is_recurrent(ppo), "ppo.demo_init.enabled",
            "needs the memoryless MLP policy (ppo.policy=mlp, ppo.frame_stack=1)")
    t0 = time.perf_counter()
    data = collect_demonstrations(cfg, make_env, make_controller)
    t_collect = time.perf_counter() - t0
    ds = demonstration_dataset(data, float(ppo.gamma), float(ppo.reward_scale), bool(di.success_only))
    gen = torch.Generator().manual_seed(int(cfg.seed))
    as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
    mse = fit_actor(actor, as_t(ds["bc_obs"]), as_t(ds["bc_act"]), P.OBS_KEY, int(di.epochs), int(di.batch_size),
                    float(di.lr), float(di.log_std), gen)
    ev = None
    if bool(di.critic):
        ev = fit_critic(critic, as_t(ds["value_obs"]), as_t(ds["value_return"]), P.OBS_KEY, int(di.epochs),
                        int(di.batch_size), float(di.lr), gen)
    stats = {"demo_episodes": ds["episodes"], "demo_successes": ds["successes"],
             "demo_success_rate": ds["successes"] / ds["episodes"], "bc_transitions": int(ds["bc_obs"].shape[0]),
             "bc_from_successes": ds["bc_from_successes"], "bc_mse": mse, "critic_explained_variance": ev,
             "collect_s": t_collect, "total_s": time.perf_counter() - t0}
    if bool(di.success_only) and not ds["bc_from_successes"]:
        print("rockrl.train: demo_init: no demonstration succeeded; cloned all complete episodes", file=sys.stderr)
    ev_txt = "-" if ev is None else f"{ev:.2f}"
    print(f"rockrl.train: demo_init: {ds['successes']}/{ds['episodes']} scripted episodes succeeded; cloned "
          f"{stats['bc_transitions']} steps (MSE {mse:.4f}), critic explained variance {ev_txt}, "
          f"{stats['total_s']:.0f} s", file=sys.stderr)
    return stats


def enabled(ppo) -> bool:
    return bool(cfg_get(cfg_get(ppo, "demo_init", {}) or {}, "enabled", False))
