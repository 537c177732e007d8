"""Warm start from demonstrations (beyond the paper): behaviour cloning of the scripted controller.

PPO from a random Gaussian policy spends most of the paper's 15M env steps discovering the capture motion
(approach beyond the rock, dig under it, curl, lift). The scripted controller (``cfg.teacher_policy``,
rockrl.task.scripted) already solves most episodes, so with ``ppo.demo_init.enabled`` training starts from it:

1. roll the controller in an env of its own (``demo_init.num_envs`` envs, the training config otherwise:
   same scenario, randomisation, fidelity) for ``demo_init.rollouts`` x task.horizon steps;
2. fit the actor's mean to its actions (MSE on the clipped [-1, 1] actions), on the episodes that ended in
   success when ``success_only`` (filtered behaviour cloning; all episodes if none succeeded), and set the
   state-independent log-std to ``demo_init.log_std`` (small: PPO explores around the cloned motion);
3. fit the critic to the discounted returns of the controller's complete episodes (rewards scaled by
   ppo.reward_scale, as PPO sees them), so the first PPO advantages are not those of a random critic.

Cloning alone compounds its errors: the controller is a state machine (approach, descend, drag, curl, carry)
and the network, which sees only o_t, drifts into states the controller never visited (measured on an H100:
MSE 0.002 on 248k demonstration steps, yet 0.02 closed-loop success where the controller has 0.96). So with
``demo_init.dagger_rounds`` = k > 0, k DAgger rounds follow (Ross et al. 2011): the cloned policy drives
(deterministic mean), the controller runs alongside in shadow on the same observations (its phase machine
follows the policy's trajectory) and labels every visited state with its action; the labels are added to the
set and the actor is refitted on all of it. The critic is fitted to the returns of the last rollout (the
policy PPO starts from).

Only the memoryless MLP policy is supported (``ppo.policy=mlp``, ``ppo.frame_stack=1``): the controller
reads the paper's 17-d observation, the cloned network sees the same.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl.util.console import say
from rockrl.learn import ppo as P
from rockrl.util.cfg import with_num_envs
from rockrl.config import load_callable
from rockrl.util.errors import require


def demo_config(cfg: DictConfig) -> DictConfig:
    """The training config with the demonstration env's size (ppo.demo_init.num_envs)."""
    return with_num_envs(cfg, int(cfg.ppo.demo_init.num_envs))


def demo_env(cfg: DictConfig, make_env, make_controller=None):
    """(env, controller) of the demonstrations: demo_init.num_envs envs, seeded apart from the training env."""
    env = make_env(demo_config(cfg))
    env.set_seed(int(cfg.seed) + 7_919)  # episodes distinct from the training env's first ones
    return env, teacher_for(env, cfg, make_controller)


def controller_for(env, cfg: DictConfig, make_controller=None):
    """The scripted controller (``make_controller``, else cfg.baseline_policy) built for ``env``."""
    return (make_controller or load_callable(cfg.baseline_policy, "baseline_policy"))(env)


def teacher_for(env, cfg: DictConfig, make_controller=None):
    """The controller that demonstrates and labels (ppo.demo_init, ppo.guidance, dev/dagger_finetune.py):
    ``make_controller``, else cfg.teacher_policy, else (null) cfg.baseline_policy. The default teacher,
    rockrl.task.scripted.MemorylessCapturePolicy, is the evaluation baseline's strategy with its phase read from o_t, so
    that the label of a state visited by the policy does not depend on the controller's own history in shadow."""
    if make_controller is None and cfg.teacher_policy:
        make_controller = load_callable(cfg.teacher_policy, "teacher_policy")
    return controller_for(env, cfg, make_controller)


EXPERT_KEY = "expert_action"  # the controller's action for the visited state (DAgger rounds, ppo.guidance)


class ExpertLabels(TensorDictModuleBase):
    """The controller, fed the observation of ``td``, writes its action (clipped to [-1, 1]) as ``expert_action``
    and nothing else: the env steps the driver's action. Its phase machine follows the driver's trajectory and
    resets per env where the env's step counter is 0. The DAgger rounds' ShadowLabeller and, after the actor, the
    PPO collector (ppo.guidance) label with it."""

    def __init__(self, controller):
        super().__init__()
        self.controller = controller
        self.in_keys, self.out_keys = [P.OBS_KEY], [EXPERT_KEY]

    def forward(self, td):
        shadow = TensorDict({P.OBS_KEY: td.get(P.OBS_KEY)}, batch_size=td.batch_size, device=td.device)
        td.set(EXPERT_KEY, self.controller(shadow).get("action").clamp(-1.0, 1.0))
        return td


class ShadowLabeller:
    """DAgger driver: the policy's deterministic action drives the env; the controller, fed the same
    observations (so its phases follow this trajectory), writes its own action as ``expert_action``."""

    def __init__(self, actor, controller):
        self.actor, self.label = actor, ExpertLabels(controller)

    def __call__(self, td):
        self.label(td)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.actor(TensorDict({P.OBS_KEY: td.get(P.OBS_KEY)}, batch_size=td.batch_size))
        td.set("action", out.get("loc").clamp(-1.0, 1.0))
        return td


def rollout(env, driver, cfg: DictConfig) -> TensorDict:
    """demo_init.rollouts x task.horizon steps of all envs under ``driver`` (auto-reset, never breaking)."""
    steps = int(cfg.ppo.demo_init.rollouts) * int(cfg.task.horizon)
    with torch.no_grad():
        return env.rollout(max_steps=steps, policy=driver, break_when_any_done=False, auto_reset=True)


def dagger_rollout(env, actor, controller, cfg: DictConfig) -> tuple[TensorDict, torch.Tensor, torch.Tensor]:
    """One DAgger round's data: a :func:`rollout` driven by ``actor`` with ``controller`` labelling in shadow
    (ShadowLabeller); returns (the rollout, its observations [steps, obs_dim], the labels [steps, 3], clipped)."""
    data = rollout(env, ShadowLabeller(actor, controller), cfg)
    obs = data.get(P.OBS_KEY).reshape(-1, data.get(P.OBS_KEY).shape[-1]).float()
    return data, obs, data.get(EXPERT_KEY).reshape(-1, 3).float()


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
              log_std: float | None, gen: torch.Generator) -> float:
    """MSE regression of the actor's mean on ``action``; sets the log-std (every dim; None keeps the actor's own);
    returns the final-epoch MSE."""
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
    if log_std is not None:
        P.set_log_std(actor, log_std)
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


def success_rate(data: TensorDict) -> float:
    """Success rate of the complete episodes of a rollout [N, T] (nan if none finished)."""
    done = data.get(("next", "done")).reshape(data.shape).cpu().numpy().astype(bool)
    success = data.get(("next", "episode", "success")).reshape(data.shape).cpu().numpy().astype(bool)
    return float(success[done].mean()) if done.any() else float("nan")


def warm_start(actor, critic, cfg: DictConfig, make_env, device, make_controller=None) -> dict:
    """Clone the controller into ``actor`` (+ DAgger rounds) and fit ``critic``; returns the stats it printed."""
    ppo = cfg.ppo
    di = ppo.demo_init
    require(P.policy_in_key(ppo) == P.OBS_KEY and not P.is_recurrent(ppo), "ppo.demo_init.enabled",
            "needs the memoryless MLP policy (ppo.policy=mlp, ppo.frame_stack=1)")
    t0 = time.perf_counter()
    gen = torch.Generator().manual_seed(int(cfg.seed))
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    fit = lambda o, a: fit_actor(actor, o, a, P.OBS_KEY, int(di.epochs), int(di.batch_size), float(di.lr),  # noqa: E731
                                 float(di.log_std), gen)
    env, controller = demo_env(cfg, make_env, make_controller)
    try:
        data = rollout(env, controller, cfg)
        t_collect = time.perf_counter() - t0
        ds = demonstration_dataset(data, float(ppo.gamma), float(ppo.reward_scale), bool(di.success_only))
        bc_obs, bc_act = as_t(ds["bc_obs"]), as_t(ds["bc_act"])
        mse = fit(bc_obs, bc_act)
        rounds = []
        for _ in range(int(di.dagger_rounds)):
            data, obs, label = dagger_rollout(env, actor, controller, cfg)
            bc_obs, bc_act = torch.cat([bc_obs, obs.to(device)]), torch.cat([bc_act, label.to(device)])
            rounds.append({"policy_success_rate": success_rate(data), "labelled_steps": int(obs.shape[0])})
            mse = fit(bc_obs, bc_act)
            say(f"rockrl.train: demo_init: DAgger round {len(rounds)}: the cloned policy succeeded in "
                f"{rounds[-1]['policy_success_rate']:.2f} of its episodes; refitted on {bc_obs.shape[0]} steps "
                f"(MSE {mse:.4f})")
    finally:
        env.close()
    ev = None
    if bool(di.critic):  # the returns of the last rollout: the controller's, or the cloned policy's
        vs = demonstration_dataset(data, float(ppo.gamma), float(ppo.reward_scale), False) if rounds else ds
        ev = fit_critic(critic, as_t(vs["value_obs"]), as_t(vs["value_return"]), P.OBS_KEY, int(di.epochs),
                        int(di.batch_size), float(di.lr), gen)
    stats = {"demo_episodes": ds["episodes"], "demo_successes": ds["successes"],
             "demo_success_rate": ds["successes"] / ds["episodes"], "bc_transitions": int(bc_obs.shape[0]),
             "bc_from_successes": ds["bc_from_successes"], "bc_mse": mse, "dagger_rounds": rounds,
             "critic_explained_variance": ev, "collect_s": t_collect, "total_s": time.perf_counter() - t0}
    if bool(di.success_only) and not ds["bc_from_successes"]:
        say("rockrl.train: demo_init: no demonstration succeeded; cloned all complete episodes")
    ev_txt = "-" if ev is None else f"{ev:.2f}"
    say(f"rockrl.train: demo_init: {ds['successes']}/{ds['episodes']} scripted episodes succeeded; cloned "
        f"{stats['bc_transitions']} steps (MSE {mse:.4f}, {len(rounds)} DAgger rounds), critic explained "
        f"variance {ev_txt}, {stats['total_s']:.0f} s")
    return stats


def enabled(ppo) -> bool:
    return bool(ppo.demo_init.enabled)


# --------------------------------------------------------------------------------------------------
# expert guidance during PPO (ppo.guidance)
# --------------------------------------------------------------------------------------------------
def guidance_enabled(ppo) -> bool:
    return bool(ppo.guidance.enabled)


def guidance_coef(ppo, frames: int) -> float:
    """Weight of the expert log-likelihood term (:func:`expert_loss`) for the update after ``frames`` env steps:
    ppo.guidance.coef, falling linearly to 0 at ppo.guidance.decay_steps (0 = constant); 0 when guidance is off."""
    if not guidance_enabled(ppo):
        return 0.0
    g = ppo.guidance
    coef, steps = float(g.coef), int(g.decay_steps)
    return coef if steps <= 0 else coef * max(0.0, 1.0 - float(frames) / steps)


def guided_policy(policy, env, cfg: DictConfig, make_controller=None):
    """The collection policy followed by ExpertLabels (``env``: the base env the controller reads)."""
    return TensorDictSequential(policy, ExpertLabels(teacher_for(env, cfg, make_controller)))


def expert_loss(actor, batch) -> torch.Tensor:
    """Negative log-likelihood of the controller's labels (``expert_action``) under the policy's Gaussian, up to
    its constant, with the std held fixed (detached): mean over steps and action dims of (mu - a_e)^2 / (2 std^2).

    Why the likelihood and not a plain MSE: PPO's surrogate pulls on the mean as A (a - mu) / std^2, i.e. ~A / std
    per sample; at the small std after cloning (0.08) a plain MSE term would need a ~1/(2 std^2) = 78x larger
    weight to compete. Scaled like this, ppo.guidance.coef = 1 weighs the expert as one more demonstration-sized
    log-likelihood term, as in DAPG, at any std (the std is detached so the term never widens the policy)."""
    params = actor.get_dist_params(batch.select(*actor.in_keys).clone(False))
    var = params.get("scale").detach() ** 2
    return ((params.get("loc") - batch.get(EXPERT_KEY)) ** 2 / (2.0 * var)).mean()
