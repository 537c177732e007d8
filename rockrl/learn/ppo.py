"""PPO pieces on TorchRL 0.15: networks, loss, advantage, collector and one PPO update.

The algorithm follows Stable-Baselines3's PPO, which the paper used, so that ``ppo=paper`` means the
paper's numbers with SB3's semantics:

- separate actor and critic MLPs (``ppo.hidden_sizes``, ``ppo.activation``), linear output layers,
  orthogonal init (hidden gain sqrt(2), policy head 0.01, value head 1);
- a diagonal Gaussian policy with a state-independent learned log-std (init ``ppo.log_std_init``; the std it samples
  with is floored at ``ppo.min_std``, and a log-std below the floor gets no gradient, so it stays there);
  ``ppo.std_mode: state`` makes the log-std an output of the policy network instead (below);
  the sampled action is stored unclipped (PPO's ratio uses it) and clipped to [-1, 1] only on its
  way into the env (``clip_env_actions``), as SB3 does;
- GAE computed once per rollout (before the epochs) with bootstrapping on truncation (TorchRL GAE uses
  ``terminated`` to stop bootstrapping and ``done`` to cut trajectories);
- per-minibatch advantage normalisation, clipped surrogate, MSE value loss x ``value_coef``, entropy
  bonus x ``entropy_coef``, global grad-norm clipping, Adam(eps=1e-5 as SB3).

Options beyond the paper (off by default):

- ``ppo.frame_stack: k > 1``: the policy and value nets see the last k observations concatenated
  (``observation_stack``, TorchRL ``CatFrames`` on the env; a reset fills the stack with the reset
  observation). ``observation`` itself stays the paper's 17-d o_t (the scripted baseline reads it).
- ``ppo.policy: lstm``: sb3-contrib RecurrentPPO's layout: separate actor and critic LSTMs
  (``ppo.lstm_hidden_size``) feeding the MLPs; TorchRL ``LSTMModule`` with its state in the env via
  ``TensorDictPrimer`` and reset by ``InitTracker``'s ``is_init``. The collector runs actor and critic
  so both recurrent states are stored; the loss and GAE replay them in recurrent mode over chunks of
  ``ppo.lstm_seq_len`` consecutive steps of one env (truncated BPTT from the stored state).

Options for learning from scratch at GPU scale (defaults = the paper's):

- ``ppo.clip_grad: separate``: the actor's and the critic's gradients each clipped to ``max_grad_norm``
  (``joint``: one norm over both, SB3). With one clip, a critic regressing large returns dominates the joint norm
  and every step of the actor is shrunk with it. Both pre-clip norms are logged (grad_norm_actor, grad_norm_critic).
- ``ppo.lr_schedule: adaptive_kl``: rsl_rl's KL-adaptive learning rate towards ``ppo.desired_kl`` (``_adapt_lr``).
- ``ppo.clip_value: true``: PPO's clipped value loss (rsl_rl, SB3's clip_range_vf = clip_epsilon).
- ``ppo.bounds_loss_coef: c > 0``: rl_games' bounds loss, c * sum_i relu(|mu_i| - 1.1)^2 over the action dims,
  averaged over the minibatch (``loss_bounds``). Why: the env clips actions to [-1, 1], so where the Gaussian's mean
  has drifted past the bound nearly every sample runs the same command, the surrogate's gradient for that dimension
  vanishes and nothing brings the mean back: the policy is stuck at a cylinder's full speed. The term acts only
  beyond 1.1, where the deterministic policy's command is +-1 anyway. ``mean_beyond_bounds`` (logged either way) is
  the fraction of the rollout's (step, action) means outside [-1, 1].
- ``ppo.std_mode: state`` (``global``: the learned log-std vector above, SB3): the actor MLP outputs 2 x action_dim
  values, the mean and a log-std per observation (tensordict ``NormalParamExtractor``, exp mapping, the same
  ``ppo.min_std`` floor and no gradient below it). The log-std half of the output layer starts with zero weights
  and bias ``ppo.log_std_init``, so a fresh policy samples with exp(log_std_init) everywhere, as the global one
  does; the mean half keeps the output gain 0.01. Why: the capture needs a fast, exploring approach and then a
  precise hold at the goal, and one global std must serve both; a state-dependent std (SAC-style heads) can be
  small where precision pays and large where exploration does (RESULTS.md: the sampling policy succeeds more often
  than its mean, which carries the arm to the end of its stroke).
- ``ppo.max_std: s`` (null: none): a smooth ceiling on the std, either mode: log-std = log s - softplus(log s - raw),
  which is the raw log-std well below the ceiling and tends to log s above it, with a gradient everywhere (a clamp
  would hold every state at the ceiling, the fresh policy's first included, once a step pushed it there). Why: with
  the std per state, the entropy bonus raises the log-std at the same rate in every state, and in states where
  nothing the policy does changes the return (the rock lost) no surrogate gradient holds it down (RESULTS.md, run G:
  a mean std of ~2 in the episodes that lost the rock). It must lie above exp(log_std_init), the fresh policy's std.
"""

from __future__ import annotations

import math

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import CatFrames, ClipTransform, EnvBase, InitTracker, TransformedEnv
from torchrl.modules import IndependentNormal, LSTMModule, ProbabilisticActor, ValueOperator, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from rockrl.config import minibatch_size
from rockrl.util.errors import require

OBS_KEY = "observation"
STACK_KEY = "observation_stack"  # the last ppo.frame_stack observations, oldest first (CatFrames)
ACTION_KEY = "action"
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
BOUNDS_SOFT = 1.1  # |mean| past which ppo.bounds_loss_coef acts (rl_games' soft bound), in units of the action range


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


def frame_stack(ppo) -> int:
    return int(ppo.frame_stack)


def is_recurrent(ppo) -> bool:
    return str(ppo.policy) == "lstm"


def policy_in_key(ppo) -> str:
    """The observation key the networks read: the paper's o_t, or the frame stack."""
    return STACK_KEY if frame_stack(ppo) > 1 else OBS_KEY


def _lstm(in_key: str, prefix: str, in_dim: int, ppo) -> LSTMModule:
    """One LSTM layer; its (h, c) live in the tensordict as ``<prefix>_h``/``<prefix>_c`` (primer in the env)."""
    hidden = int(ppo.lstm_hidden_size)
    return LSTMModule(input_size=in_dim, hidden_size=hidden, in_keys=[in_key, f"{prefix}_h", f"{prefix}_c"],
                      out_keys=[f"{prefix}_out", ("next", f"{prefix}_h"), ("next", f"{prefix}_c")])


def ceiled_log_std(raw: torch.Tensor, log_max: float | None) -> torch.Tensor:
    """The log-std under the smooth ceiling ``log_max`` (ppo.max_std's log; None: ``raw`` unchanged)."""
    return raw if log_max is None else log_max - nn.functional.softplus(log_max - raw)


def bounded_std(raw: torch.Tensor, log_max: float | None, min_std: float) -> torch.Tensor:
    """The std of raw log-std ``raw``: exp of it under the smooth ceiling ``log_max``, floored at ``min_std`` (no
    gradient below the floor)."""
    return torch.exp(ceiled_log_std(raw, log_max)).clamp_min(min_std)


def raw_log_std(value: float, log_max: float | None) -> float:
    """The raw log-std that :func:`ceiled_log_std` maps to ``value`` (below the ceiling: its inverse; at or above
    it, a raw log-std 20 above the ceiling, whose std is the ceiling to 2e-9)."""
    if log_max is None:
        return float(value)
    if value >= log_max:
        return log_max + 20.0
    return log_max - math.log(math.expm1(log_max - value))


def _log_max(ppo) -> float | None:
    """log(ppo.max_std), None without a ceiling (a checkpoint's config from before the option reads as null:
    rockrl.config.upgrade_saved)."""
    return None if ppo.max_std is None else math.log(float(ppo.max_std))


class StateNormalParams(NormalParamExtractor):
    """ppo.std_mode=state: (loc, scale) from the MLP's 2 x action_dim outputs, scale = max(exp(log-std), min_std)
    with the log-std under the ceiling ``log_max`` (:func:`ceiled_log_std`)."""

    def __init__(self, min_std: float, log_max: float | None = None):
        super().__init__(scale_mapping="exp", scale_lb=float(min_std))
        self.log_max = log_max

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        tensor, *others = tensors
        loc, raw = tensor.chunk(2, -1)
        return (loc, bounded_std(raw, self.log_max, self.scale_lb), *others)


class GlobalNormalScale(AddStateIndependentNormalScale):
    """ppo.std_mode=global: a learned log-std vector, scale = max(exp(log-std), min_std), the log-std under the
    ceiling ``log_max`` (:func:`ceiled_log_std`)."""

    def __init__(self, action_dim: int, init_value: float, min_std: float, log_max: float | None = None):
        super().__init__(action_dim, scale_mapping="exp", init_value=raw_log_std(init_value, log_max),
                         scale_lb=float(min_std))
        self.log_max = log_max

    def std(self) -> torch.Tensor:
        """The std per action dimension (what forward expands over a batch)."""
        return bounded_std(self.state_independent_scale, self.log_max, self.scale_lb)

    def forward(self, loc: torch.Tensor, *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # expanded before it is mapped, as the parent does: the same gradient, summed in the same order, bit for bit
        return (loc, bounded_std(self.state_independent_scale.expand_as(loc), self.log_max, self.scale_lb), *others)


def state_std(ppo) -> bool:
    """ppo.std_mode=state: the log-std is an output of the policy network (module docstring)."""
    return str(ppo.std_mode) == "state"


def make_actor(obs_dim: int, action_dim: int, ppo: DictConfig, device) -> ProbabilisticActor:
    """Gaussian policy: obs -> (loc, scale); ``scale`` = max(exp(log-std), ppo.min_std), the log-std a learned
    vector (ppo.std_mode=global) or the second half of the MLP's 2 x action_dim outputs (state), under the smooth
    ceiling log(ppo.max_std) where that is set.

    ``obs_dim`` is the width of ``policy_in_key(ppo)`` (17 x ppo.frame_stack); with ppo.policy=lstm an LSTM
    sits before the MLP."""
    in_key = policy_in_key(ppo)
    lstm = _lstm(in_key, "actor_lstm", obs_dim, ppo) if is_recurrent(ppo) else None
    width = lstm.lstm.hidden_size if lstm is not None else obs_dim
    log_max = _log_max(ppo)
    if state_std(ppo):
        body = mlp(width, 2 * action_dim, list(ppo.hidden_sizes), ppo.activation, 0.01, ppo.ortho_init)
        # exp(log_std_init) for every observation
        _fill_log_std_head(body[-1], raw_log_std(float(ppo.log_std_init), log_max))
        head = StateNormalParams(float(ppo.min_std), log_max)
    else:
        body = mlp(width, action_dim, list(ppo.hidden_sizes), ppo.activation, 0.01, ppo.ortho_init)
        head = GlobalNormalScale(action_dim, float(ppo.log_std_init), float(ppo.min_std), log_max)
    module = TensorDictModule(nn.Sequential(body, head), in_keys=[lstm.out_keys[0] if lstm is not None else in_key],
                              out_keys=["loc", "scale"])
    if lstm is not None:
        module = TensorDictSequential(lstm, module)
    return ProbabilisticActor(module.to(device), in_keys=["loc", "scale"], out_keys=[ACTION_KEY],
                              distribution_class=IndependentNormal, return_log_prob=True)


def _fill_log_std_head(out: nn.Linear, value: float) -> None:
    """The log-std half (the last half of the outputs) of the state-std MLP's output layer ``out``: zero weights and
    bias ``value``, so the log-std is ``value`` whatever the observation."""
    half = out.out_features // 2
    with torch.no_grad():
        out.weight[half:].zero_()
        out.bias[half:].fill_(float(value))


def _gaussian_head(actor) -> tuple[nn.Sequential, nn.Module] | None:
    """(the MLP, the module that makes (loc, scale) of its output) of a ``make_actor`` actor; None for another."""
    for m in actor.modules():
        if isinstance(m, nn.Sequential) and len(m) == 2 and isinstance(m[0], nn.Sequential) \
                and isinstance(m[1], (AddStateIndependentNormalScale, NormalParamExtractor)):
            return m[0], m[1]
    return None


class _LocHalf(nn.Module):
    """The state-std MLP's first half of outputs: the Gaussian's mean (NormalParamExtractor's split)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).chunk(2, -1)[0]


def mean_network(actor) -> nn.Module | None:
    """The module from the MLP's input to the Gaussian's mean (the deterministic action): the MLP itself
    (ppo.std_mode=global) or its first action_dim outputs (state); None for an actor not made by ``make_actor``."""
    found = _gaussian_head(actor)
    if found is None:
        return None
    body, head = found
    return _LocHalf(body) if isinstance(head, NormalParamExtractor) else body


def make_critic(obs_dim: int, ppo: DictConfig, device):
    """State-value MLP (``state_value``); with ppo.policy=lstm behind its own LSTM (RecurrentPPO's default)."""
    in_key = policy_in_key(ppo)
    lstm = _lstm(in_key, "critic_lstm", obs_dim, ppo) if is_recurrent(ppo) else None
    width = lstm.lstm.hidden_size if lstm is not None else obs_dim
    net = mlp(width, 1, list(ppo.hidden_sizes), ppo.activation, 1.0, ppo.ortho_init)
    value = ValueOperator(net, in_keys=[lstm.out_keys[0] if lstm is not None else in_key])
    return (TensorDictSequential(lstm, value) if lstm is not None else value).to(device)


def clip_env_actions(env: EnvBase) -> TransformedEnv:
    """Clip the action to [-1, 1] on its way into the env; the rollout keeps the unclipped sample."""
    return TransformedEnv(env, ClipTransform(in_keys_inv=[ACTION_KEY], low=-1.0, high=1.0))


def make_policy_env(env: EnvBase, ppo) -> TransformedEnv:
    """The env as the PPO networks see it: actions clipped, plus the frame stack (ppo.frame_stack > 1) and
    ``is_init`` (ppo.policy=lstm). Add the recurrent-state primers with ``add_recurrent_primers`` once the
    networks exist."""
    env = clip_env_actions(env)
    k = frame_stack(ppo)
    if k > 1:  # padding "same": a reset fills all k slots with the reset observation
        env.append_transform(CatFrames(N=k, dim=-1, in_keys=[OBS_KEY], out_keys=[STACK_KEY], padding="same"))
    if is_recurrent(ppo):
        env.append_transform(InitTracker())
    return env


def add_recurrent_primers(env: TransformedEnv, *nets) -> TransformedEnv:
    """Register each LSTM's (h, c) in the env specs (zeros at reset), so rollouts carry them step to step."""
    for net in nets:
        for m in net.modules():
            if isinstance(m, LSTMModule):
                env.append_transform(m.make_tensordict_primer())
    return env


def collection_policy(actor, critic, ppo):
    """What the collector runs: the actor; with an LSTM critic also the critic, so its state is stored."""
    return TensorDictSequential(actor, critic) if is_recurrent(ppo) else actor


def sequence_length(ppo, rollout_steps: int) -> int:
    """Steps per BPTT chunk of the LSTM (capped at the rollout length); 1 for the MLP."""
    if not is_recurrent(ppo):
        return 1
    seq = min(int(ppo.lstm_seq_len), int(rollout_steps))
    require(rollout_steps % seq == 0, "ppo.lstm_seq_len",
            f"must divide the rollout length per env ({rollout_steps} steps)", seq)
    return seq


def make_loss(actor: ProbabilisticActor, critic: ValueOperator, ppo: DictConfig) -> tuple[ClipPPOLoss, GAE]:
    loss = ClipPPOLoss(
        actor, critic,
        clip_epsilon=float(ppo.clip_epsilon),
        entropy_bonus=float(ppo.entropy_coef) > 0,
        entropy_coeff=float(ppo.entropy_coef),
        critic_coeff=float(ppo.value_coef),
        loss_critic_type="l2",
        normalize_advantage=bool(ppo.normalize_advantage),
        # ppo.clip_value (beyond the paper, off = SB3's default): the value prediction clipped to the rollout's
        # value +- clip_epsilon (max of the clipped and unclipped errors), as rsl_rl does
        clip_value=float(ppo.clip_epsilon) if bool(ppo.clip_value) else None,
    )
    # LSTM critic: one value-net pass over [o_0..o_T-1, o'_T-1] per env (shifted), so the states stay in order
    advantage = GAE(gamma=float(ppo.gamma), lmbda=float(ppo.gae_lambda), value_network=critic, average_gae=False,
                    shifted=is_recurrent(ppo))
    return loss, advantage


def bounds_loss(loc: torch.Tensor) -> torch.Tensor:
    """rl_games' bounds loss of the policy means ``loc`` [..., A] (module docstring): the minibatch mean of
    sum_i relu(|loc_i| - BOUNDS_SOFT)^2 (0 while every mean is within the soft bound)."""
    return (torch.relu(loc.abs() - BOUNDS_SOFT) ** 2).sum(-1).mean()


def make_optimizer(loss: ClipPPOLoss, ppo: DictConfig) -> torch.optim.Optimizer:
    return torch.optim.Adam(loss.parameters(), lr=float(ppo.lr), eps=1e-5)


def lr_at(ppo: DictConfig, frames_done: int) -> float:
    """Learning rate for the next update: constant, or linear to 0 over ppo.total_steps (SB3 style). With
    ``adaptive_kl`` the update keeps the optimizer's own lr (started at ppo.lr) and adapts it (``_adapt_lr``)."""
    if ppo.lr_schedule == "linear":
        return float(ppo.lr) * max(0.0, 1.0 - frames_done / float(ppo.total_steps))
    return float(ppo.lr)


def make_collector(env: EnvBase, policy, frames_per_batch: int, total_frames: int,
                   device) -> Collector:
    """Synchronous single-process collector over the batched env (one env object, N rows). No trajectory ids:
    nothing here reads them, and keeping them asks the device whether any env ended at every step (a host sync
    that idles the GPU while the CPU queues the next step)."""
    return Collector(env, policy, frames_per_batch=int(frames_per_batch), total_frames=int(total_frames),
                     device=device, storing_device=device, auto_register_policy_transforms=False,
                     track_traj_ids=False)


def make_minibatch_buffer(frames_per_batch: int, ppo: DictConfig, device, seq_len: int = 1) -> ReplayBuffer:
    """Minibatches of single transitions, or (LSTM, ``seq_len`` > 1) of whole ``seq_len``-step chunks:
    minibatch_size // seq_len chunks each (at least one)."""
    return ReplayBuffer(storage=LazyTensorStorage(int(frames_per_batch) // seq_len, device=device),
                        sampler=SamplerWithoutReplacement(), batch_size=max(1, minibatch_size(ppo) // seq_len))


def ppo_update(data: TensorDictBase, loss: ClipPPOLoss, advantage: GAE, optimizer: torch.optim.Optimizer,
               buffer: ReplayBuffer, ppo: DictConfig, lr: float, seq_len: int = 1,
               grad_sync=None, aux_loss=None) -> dict[str, float]:
    """One PPO iteration on a rollout ``data`` of shape [N, T]: GAE once, then epochs x minibatches.

    ``seq_len`` > 1 (LSTM): minibatches are chunks [B, seq_len] replayed in recurrent mode.
    ``grad_sync(params)`` (multi-GPU) averages the gradients over ranks before clipping and the step.
    ``aux_loss(minibatch)`` (weighted, e.g. the expert term of ppo.guidance) is added to every minibatch's loss
    and reported as ``loss_aux``.
    Returns mean losses and diagnostics (kl_approx, clip_fraction, grad_norm and its parts grad_norm_actor /
    grad_norm_critic before clipping, explained_variance, mean_beyond_bounds and with ppo.bounds_loss_coef > 0
    loss_bounds; with ppo.lr_schedule=adaptive_kl the lr it ended at).
    """
    with set_recurrent_mode(is_recurrent(ppo)):
        return _ppo_update(data, loss, advantage, optimizer, buffer, ppo, lr, seq_len, grad_sync, aux_loss)


def _ppo_update(data, loss, advantage, optimizer, buffer, ppo, lr, seq_len, grad_sync,
                aux_loss) -> dict[str, float]:
    adaptive = str(ppo.lr_schedule) == "adaptive_kl"
    if not adaptive:  # adaptive_kl: the optimizer keeps the lr it adapted to (saved with its state)
        for group in optimizer.param_groups:
            group["lr"] = lr
    scale = float(ppo.reward_scale)
    if scale != 1.0:
        data.set(("next", "reward"), data.get(("next", "reward")) * scale)
    with torch.no_grad():
        advantage(data)
    n, t = data.shape[0], data.shape[-1]
    flat = data.reshape(n * (t // seq_len), seq_len) if is_recurrent(ppo) else data.reshape(-1)
    params = [p for g in optimizer.param_groups for p in g["params"]]
    actor_params = list(loss.actor_network_params.values(True, True))
    critic_params = list(loss.critic_network_params.values(True, True))
    separate = str(ppo.clip_grad) == "separate"
    max_norm = float(ppo.max_grad_norm)
    desired_kl = float(ppo.desired_kl)
    lr_bounds = tuple(float(b) for b in ppo.lr_bounds)
    kl_holder = torch.zeros(1, device=params[0].device) if adaptive and grad_sync is not None else None
    # diagnostics stay on the device as tensors (summed per minibatch) and are read once at the end: a float()
    # per statistic per minibatch would make the host wait for the device after every optimizer step
    sums: dict[str, torch.Tensor] = {}
    count = 0
    bounds_coef = float(ppo.bounds_loss_coef)
    beyond = (data.get("loc").abs() > 1.0).float().mean() if "loc" in data.keys() else None  # the rollout's means
    for _ in range(int(ppo.epochs)):
        buffer.empty()
        buffer.extend(flat)
        for batch in buffer:
            out = loss(batch)
            total = out["loss_objective"] + out["loss_critic"]
            if "loss_entropy" in out.keys():
                total = total + out["loss_entropy"]
            if aux_loss is not None:
                out["loss_aux"] = aux_loss(batch)
                total = total + out["loss_aux"]
            dist = None
            if bounds_coef > 0:  # the means now, with gradient (the loss's actor shares the optimised parameters)
                dist = loss.actor_network.get_dist(batch.copy())
                out["loss_bounds"] = bounds_coef * bounds_loss(dist.mean)
                total = total + out["loss_bounds"]
            if "entropy" not in out.keys():  # no bonus: TorchRL skips the entropy; the same closed form, for the logs
                with torch.no_grad():
                    dist = dist if dist is not None else loss.actor_network.get_dist(batch.copy())
                    out["entropy"] = dist.entropy().mean()
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            kl = _gaussian_kl(loss.actor_network, batch) if adaptive else None
            if grad_sync is not None:
                if kl_holder is not None and kl is not None:  # the KL rides on the gradients' all-reduce
                    kl_holder.grad = kl.reshape(1).clone()
                    grad_sync(params + [kl_holder])
                    kl = kl_holder.grad.reshape(())
                else:
                    grad_sync(params)
            # pre-clip norms of each network (the global norm is their root sum of squares)
            norm_actor = _grad_norm(actor_params)
            norm_critic = _grad_norm(critic_params)
            if separate:  # each network to max_grad_norm: a large critic gradient no longer shrinks the actor's step
                _clip_to(actor_params, norm_actor, max_norm)
                _clip_to(critic_params, norm_critic, max_norm)
                grad_norm = torch.sqrt(norm_actor**2 + norm_critic**2)
            else:  # one clip over both (SB3, the paper)
                grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
            if kl is not None:
                _adapt_lr(optimizer, float(kl), desired_kl, lr_bounds)  # rsl_rl: one host read per minibatch, by design
            optimizer.step()
            stats = {k: out[k] for k in ("loss_objective", "loss_critic", "loss_entropy", "loss_aux", "loss_bounds",
                                         "entropy", "kl_approx", "clip_fraction", "explained_variance")
                     if k in out.keys()}
            stats["grad_norm"] = grad_norm
            stats["grad_norm_actor"] = norm_actor
            stats["grad_norm_critic"] = norm_critic
            for k, v in stats.items():
                # (TorchRL reports explained_variance per chunk position for [B, L] LSTM minibatches: averaged)
                v = v.detach().float().mean()
                sums[k] = sums[k] + v if k in sums else v
            count += 1
    if beyond is not None:
        sums["mean_beyond_bounds"] = beyond * max(count, 1)  # one value per rollout (divided by count below)
    keys = list(sums)
    values = torch.stack([sums[k] for k in keys]).cpu().tolist() if keys else []  # the one host read
    metrics = {k: v / max(count, 1) for k, v in zip(keys, values)}
    metrics["minibatch_updates"] = count
    if adaptive:
        metrics["lr"] = float(optimizer.param_groups[0]["lr"])
    return metrics


def _gaussian_kl(actor, batch: TensorDictBase) -> torch.Tensor | None:
    """Mean closed-form KL(pi_rollout || pi) of the diagonal Gaussians over a minibatch (rsl_rl's adaptive-lr
    measure), from the rollout's stored ``loc``/``scale`` and the actor now; None where the rollout lacks them."""
    if "loc" not in batch.keys() or "scale" not in batch.keys():
        return None
    with torch.no_grad():
        dist = actor.get_dist(batch.copy())  # a shallow copy: the rollout's loc/scale stay in the batch
        mu, sigma = dist.mean, dist.stddev
        mu0, sigma0 = batch.get("loc"), batch.get("scale")
        kl = (torch.log(sigma / sigma0) + (sigma0**2 + (mu0 - mu) ** 2) / (2.0 * sigma**2) - 0.5).sum(-1)
    return kl.mean()


def _grad_norm(params: list[torch.Tensor]) -> torch.Tensor:
    """L2 norm of the gradients of ``params`` (0 where none), as a device tensor (no host sync)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros((), device=params[0].device if params else None)
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.detach().float()) for g in grads]))


def _clip_to(params: list[torch.Tensor], norm: torch.Tensor, max_norm: float) -> None:
    """Scale the gradients of ``params`` by min(1, max_norm / norm), as clip_grad_norm_ (no host sync)."""
    coef = torch.clamp(max_norm / (norm + 1e-6), max=1.0)
    for p in params:
        if p.grad is not None:
            p.grad.detach().mul_(coef.to(p.grad.dtype))


def _adapt_lr(optimizer: torch.optim.Optimizer, kl: float, desired_kl: float,
              lr_bounds: tuple[float, float]) -> None:
    """rsl_rl's adaptive learning rate (Rudin et al. 2021): lr / 1.5 where KL > 2 desired_kl, lr x 1.5 where
    0 < KL < desired_kl / 2, within ``lr_bounds`` (ppo.lr_bounds); KL measured as rsl_rl does (``_gaussian_kl``), once per minibatch
    before its step (reading it is this option's one host sync per minibatch)."""
    lr = float(optimizer.param_groups[0]["lr"])
    if kl > 2.0 * desired_kl:
        lr = max(lr_bounds[0], lr / 1.5)
    elif 0.0 < kl < 0.5 * desired_kl:
        lr = min(lr_bounds[1], lr * 1.5)
    for group in optimizer.param_groups:
        group["lr"] = lr


def set_log_std(actor: ProbabilisticActor, value: float) -> None:
    """Set the log-std of the Gaussian policy to ``value`` on every action dimension (ppo.std_mode=state: for every
    observation too, the log-std head's weights zeroed and its bias ``value``); under ppo.max_std the raw log-std
    that maps to ``value`` (:func:`raw_log_std`: the ceiling for a value at or above it)."""
    found = _gaussian_head(actor)
    if found is None:
        return
    body, head = found
    log_max = getattr(head, "log_max", None)
    if isinstance(head, NormalParamExtractor):
        _fill_log_std_head(body[-1], raw_log_std(value, log_max))
    else:
        with torch.no_grad():
            head.state_independent_scale.fill_(raw_log_std(value, log_max))


def sampled_scale(actor: ProbabilisticActor, data: TensorDictBase | None = None) -> torch.Tensor | None:
    """The std the policy samples with, [..., action_dim]: ppo.std_mode=global its learned vector now (at least
    ppo.min_std, under ppo.max_std); state the rollout ``data``'s ``scale`` per step (None without ``data``)."""
    found = _gaussian_head(actor)
    head = found[1] if found is not None else None
    if isinstance(head, GlobalNormalScale):
        return head.std().detach()
    if isinstance(head, NormalParamExtractor) and data is not None and "scale" in data.keys():
        return data.get("scale").detach().float()
    return None


def action_std(actor: ProbabilisticActor, data: TensorDictBase | None = None) -> float:
    """Mean policy std, the std the policy samples with (at least ppo.min_std) — a learning-progress diagnostic.
    ppo.std_mode=global: exp of the learned log-std now; state: the mean of the rollout ``data``'s ``scale`` over its
    steps and action dimensions (the std the rollout sampled with; nan without ``data``)."""
    scale = sampled_scale(actor, data)
    return float("nan") if scale is None else float(scale.mean())


def action_std_spread(actor: ProbabilisticActor, data: TensorDictBase | None = None) -> dict:
    """How the std the policy samples with is spread: {"mean": :func:`action_std`, "p90": its 90th percentile over
    the rollout's (step, action dimension) pairs, "per_dim": its mean per action dimension}; nan (and no per_dim)
    where action_std is nan. With the std per state a mean can hide a tail: a few states sampling at std 2 beside
    many at 0.2 (RESULTS.md, run G)."""
    scale = sampled_scale(actor, data)
    if scale is None:
        return {"mean": float("nan"), "p90": float("nan"), "per_dim": []}
    flat = scale.reshape(-1, scale.shape[-1])
    return {"mean": float(flat.mean()), "p90": float(torch.quantile(flat.reshape(-1), 0.9)),
            "per_dim": [float(v) for v in flat.mean(0)]}
