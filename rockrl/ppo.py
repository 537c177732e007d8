"""PPO pieces on TorchRL 0.15: networks, loss, advantage, collector and one PPO update.

The algorithm follows Stable-Baselines3's PPO, which the paper used, so that ``ppo=paper`` means the
paper's numbers with SB3's semantics:

- separate actor and critic MLPs (``ppo.hidden_sizes``, ``ppo.activation``), linear output layers,
  orthogonal init (hidden gain sqrt(2), policy head 0.01, value head 1);
- a diagonal Gaussian policy with a state-independent learned log-std (init ``ppo.log_std_init``);
  the sampled action is stored unclipped (PPO's ratio uses it) and clipped to [-1, 1] only on its
  way into the env (``clip_env_actions``), as SB3 does;
- GAE computed once per rollout (before the epochs) with bootstrapping on truncation (TorchRL GAE uses
  ``terminated`` to stop bootstrapping and ``done`` to cut trajectories);
- per-minibatch advantage normalisation, clipped surrogate, MSE value loss x ``value_coef``, entropy
  bonus x ``entropy_coef``, global grad-norm clipping, Adam(eps=1e-5 as SB3).
"""

from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import ClipTransform, EnvBase, TransformedEnv
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rockrl.config import minibatch_size

OBS_KEY = "observation"
ACTION_KEY = "action"
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def mlp(in_dim: int, out_dim: int, hidden: list[int], activation: str, out_gain: float,
        ortho_init: bool) -> nn.Sequential:
    """MLP with a linear output layer; orthogonal init as SB3 (hidden sqrt(2), output ``out_gain``)."""
    layers: list[nn.Module] = []
    dims = [in_dim, *hidden]
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
    layers.append(nn.Linear(dims[-1], out_dim))
    if ortho_init:
        linears = [m for m in layers if isinstance(m, nn.Linear)]
        for i, lin in enumerate(linears):
            nn.init.orthogonal_(lin.weight, gain=out_gain if i == len(linears) - 1 else math.sqrt(2.0))
            nn.init.zeros_(lin.bias)
    return nn.Sequential(*layers)


def make_actor(obs_dim: int, action_dim: int, ppo: DictConfig, device) -> ProbabilisticActor:
    """Gaussian policy: obs -> (loc, scale); ``scale`` = exp(learned log-std), state independent."""
    net = nn.Sequential(
        mlp(obs_dim, action_dim, list(ppo.hidden_sizes), ppo.activation, 0.01, ppo.ortho_init),
        AddStateIndependentNormalScale(action_dim, scale_mapping="exp", init_value=float(ppo.log_std_init)),
    ).to(device)
    module = TensorDictModule(net, in_keys=[OBS_KEY], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=[ACTION_KEY],
                              distribution_class=IndependentNormal, return_log_prob=True)


def make_critic(obs_dim: int, ppo: DictConfig, device) -> ValueOperator:
    net = mlp(obs_dim, 1, list(ppo.hidden_sizes), ppo.activation, 1.0, ppo.ortho_init).to(device)
    return ValueOperator(net, in_keys=[OBS_KEY])


def clip_env_actions(env: EnvBase) -> TransformedEnv:
    """Clip the action to [-1, 1] on its way into the env; the rollout keeps the unclipped sample."""
    return TransformedEnv(env, ClipTransform(in_keys_inv=[ACTION_KEY], low=-1.0, high=1.0))


def make_loss(actor: ProbabilisticActor, critic: ValueOperator, ppo: DictConfig) -> tuple[ClipPPOLoss, GAE]:
    loss = ClipPPOLoss(
        actor, critic,
        clip_epsilon=float(ppo.clip_epsilon),
        entropy_bonus=float(ppo.entropy_coef) > 0,
        entropy_coeff=float(ppo.entropy_coef),
        critic_coeff=float(ppo.value_coef),
        loss_critic_type="l2",
        normalize_advantage=bool(ppo.normalize_advantage),
    )
    advantage = GAE(gamma=float(ppo.gamma), lmbda=float(ppo.gae_lambda), value_network=critic, average_gae=False)
    return loss, advantage


def make_optimizer(loss: ClipPPOLoss, ppo: DictConfig) -> torch.optim.Optimizer:
    return torch.optim.Adam(loss.parameters(), lr=float(ppo.lr), eps=1e-5)


def lr_at(ppo: DictConfig, frames_done: int) -> float:
    """Learning rate for the next update: constant, or linear to 0 over ppo.total_steps (SB3 style)."""
    if ppo.lr_schedule == "linear":
        return float(ppo.lr) * max(0.0, 1.0 - frames_done / float(ppo.total_steps))
    return float(ppo.lr)


def make_collector(env: EnvBase, actor: ProbabilisticActor, frames_per_batch: int, total_frames: int,
                   device) -> Collector:
    """Synchronous single-process collector over the batched env (one env object, N rows)."""
    return Collector(env, actor, frames_per_batch=int(frames_per_batch), total_frames=int(total_frames),
                     device=device, storing_device=device, auto_register_policy_transforms=False)


def make_minibatch_buffer(frames_per_batch: int, ppo: DictConfig, device) -> ReplayBuffer:
    return ReplayBuffer(storage=LazyTensorStorage(int(frames_per_batch), device=device),
                        sampler=SamplerWithoutReplacement(), batch_size=minibatch_size(ppo))


def ppo_update(data: TensorDictBase, loss: ClipPPOLoss, advantage: GAE, optimizer: torch.optim.Optimizer,
               buffer: ReplayBuffer, ppo: DictConfig, lr: float) -> dict[str, float]:
    """One PPO iteration on a rollout ``data`` of shape [N, T]: GAE once, then epochs x minibatches.

    Returns mean losses and diagnostics (kl_approx, clip_fraction, grad_norm, explained_variance).
    """
    for group in optimizer.param_groups:
        group["lr"] = lr
    scale = float(ppo.reward_scale)
    if scale != 1.0:
        data.set(("next", "reward"), data.get(("next", "reward")) * scale)
    with torch.no_grad():
        advantage(data)
    flat = data.reshape(-1)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    sums: dict[str, float] = {}
    count = 0
    for _ in range(int(ppo.epochs)):
        buffer.empty()
        buffer.extend(flat)
        for batch in buffer:
            out = loss(batch)
            total = out["loss_objective"] + out["loss_critic"]
            if "loss_entropy" in out.keys():
                total = total + out["loss_entropy"]
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, float(ppo.max_grad_norm))
            optimizer.step()
            stats = {k: out[k] for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy",
                                         "kl_approx", "clip_fraction", "explained_variance") if k in out.keys()}
            stats["grad_norm"] = grad_norm
            for k, v in stats.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            count += 1
    metrics = {k: v / max(count, 1) for k, v in sums.items()}
    metrics["minibatch_updates"] = count
    return metrics


def action_std(actor: ProbabilisticActor) -> float:
    """Mean policy std (exp of the state-independent log-std) — a learning-progress diagnostic."""
    for m in actor.modules():
        if isinstance(m, AddStateIndependentNormalScale):
            return float(torch.exp(m.state_independent_scale.detach()).mean())
    return float("nan")
