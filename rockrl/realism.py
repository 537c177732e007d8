"""Sim-to-real gap features (paper, discussion): actuation dead time and lag, observation noise, and a noisy,
intermittent rock-position estimate. Config group ``realism`` (``paper`` = the paper's setup, the default; ``sim2real``).

All state is per env, in torch on the env's device, reset by mask, and driven by the env's seeded generator.

* Actuation: the command a_t (m/s) reaches the valves ``delay`` control steps later and the executed speed
  follows it with a first-order lag, v <- v + (a_{t-d} - v) (1 - exp(-dt / tau)); tau = 0 is no lag.
* Observation: additive Gaussian noise on the normalised observation (then clipped to [-1, 1]); the rock
  CoM (x, z) the policy sees is an estimate: refreshed each step with probability 1 - dropout, with noise of
  ``rock_noise_std`` (m), else held. Logged raw values stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rockrl.errors import require


def _pair(section, name: str, cast):
    """``realism.actuation.<name>`` as a (low, high) range."""
    val = section.get(name)
    key = f"realism.actuation.{name}"
    require(val is not None and len(val) == 2 and cast(val[0]) <= cast(val[1]), key, "must be [low, high]", val)
    return cast(val[0]), cast(val[1])


@dataclass(frozen=True)
class RealismParams:
    delay_steps: tuple = (0, 0)
    time_constant: tuple = (0.0, 0.0)  # s
    noise_std: float = 0.0
    rock_noise_std: float = 0.0  # m
    rock_dropout: float = 0.0

    @classmethod
    def from_cfg(cls, cfg) -> "RealismParams":
        if cfg is None:
            return cls()
        act, obs = cfg.get("actuation") or {}, cfg.get("observation") or {}
        p = cls(delay_steps=_pair(act, "delay_steps", int) if act else (0, 0),
                time_constant=_pair(act, "time_constant", float) if act else (0.0, 0.0),
                noise_std=float(obs.get("noise_std", 0.0)) if obs else 0.0,
                rock_noise_std=float(obs.get("rock_noise_std", 0.0)) if obs else 0.0,
                rock_dropout=float(obs.get("rock_dropout", 0.0)) if obs else 0.0)
        require(p.delay_steps[0] >= 0, "realism.actuation.delay_steps", "must be >= 0", list(p.delay_steps))
        require(p.time_constant[0] >= 0, "realism.actuation.time_constant", "must be >= 0", list(p.time_constant))
        require(p.noise_std >= 0, "realism.observation.noise_std", "must be >= 0", p.noise_std)
        require(p.rock_noise_std >= 0, "realism.observation.rock_noise_std", "must be >= 0", p.rock_noise_std)
        require(0.0 <= p.rock_dropout <= 1.0, "realism.observation.rock_dropout", "must be in [0, 1]", p.rock_dropout)
        return p

    @property
    def active(self) -> bool:
        return (self.delay_steps[1] > 0 or self.time_constant[1] > 0 or self.noise_std > 0
                or self.rock_noise_std > 0 or self.rock_dropout > 0)


class Actuation:
    """Dead time + first-order lag between the commanded and the executed cylinder speed, per env."""

    def __init__(self, p: RealismParams, num_envs: int, control_dt: float, gen: torch.Generator, device):
        self.p, self.dt, self.gen, self.device = p, float(control_dt), gen, device
        n = num_envs
        self.buffer = torch.zeros(n, p.delay_steps[1] + 1, 3, device=device)  # [:, 0] = newest command
        self.delay = torch.zeros(n, dtype=torch.long, device=device)
        self.alpha = torch.ones(n, 1, device=device)  # 1 - exp(-dt / tau); 1 = no lag
        self.speed = torch.zeros(n, 3, device=device)

    def reset(self, mask: torch.Tensor):
        n = int(mask.shape[0])
        lo, hi = self.p.delay_steps
        delay = torch.randint(lo, hi + 1, (n,), generator=self.gen, device=self.device)
        t_lo, t_hi = self.p.time_constant
        tau = t_lo + (t_hi - t_lo) * torch.rand(n, generator=self.gen, device=self.device)
        alpha = torch.where(tau > 0, 1.0 - torch.exp(-self.dt / tau.clamp_min(1e-9)), torch.ones_like(tau))
        self.delay[mask] = delay[mask]
        self.alpha[mask] = alpha[mask].unsqueeze(-1)
        self.buffer[mask] = 0.0
        self.speed[mask] = 0.0

    def __call__(self, command: torch.Tensor) -> torch.Tensor:
        """Push this step's command (m/s, [N, 3]); return the speed the valves execute now."""
        self.buffer = torch.roll(self.buffer, 1, dims=1)
        self.buffer[:, 0] = command
        delayed = self.buffer[torch.arange(command.shape[0], device=self.device), self.delay]
        self.speed = self.speed + (delayed - self.speed) * self.alpha
        return self.speed


class RockEstimate:
    """The rock CoM (x, z) as a vision system would deliver it: noisy, sometimes not refreshed."""

    def __init__(self, p: RealismParams, num_envs: int, gen: torch.Generator, device):
        self.p, self.gen, self.device = p, gen, device
        self.estimate = torch.zeros(num_envs, 2, device=device)

    def reset(self, mask: torch.Tensor, rock_xz: torch.Tensor):
        noisy = rock_xz + self.p.rock_noise_std * torch.randn(rock_xz.shape, generator=self.gen, device=self.device)
        self.estimate[mask] = noisy[mask]

    def __call__(self, rock_xz: torch.Tensor) -> torch.Tensor:
        n = rock_xz.shape[0]
        refresh = torch.rand(n, generator=self.gen, device=self.device) >= self.p.rock_dropout
        noisy = rock_xz + self.p.rock_noise_std * torch.randn(rock_xz.shape, generator=self.gen, device=self.device)
        self.estimate = torch.where(refresh.unsqueeze(-1), noisy, self.estimate)
        return self.estimate


def observation_noise(obs: torch.Tensor, std: float, gen: torch.Generator) -> torch.Tensor:
    """Additive Gaussian noise on the normalised observation, clipped back to [-1, 1]."""
    if std <= 0:
        return obs
    return (obs + std * torch.randn(obs.shape, generator=gen, device=obs.device)).clamp(-1.0, 1.0)

