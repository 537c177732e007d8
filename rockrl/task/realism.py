"""Sim-to-real gap features (paper, discussion): actuation dead time and lag, observation noise, and a noisy,
intermittent rock-position estimate. Config group ``realism`` (``paper`` = the paper's setup, the default; ``sim2real``).

All state is per env, in torch on the env's device, reset by mask, and driven by the env's seeded generator.

* Actuation: the command a_t (m/s) reaches the valves ``delay`` control steps later and the executed speed
  follows it with a first-order lag, v <- v + (a_{t-d} - v) (1 - exp(-dt / tau)); tau = 0 is no lag.
* Observation: additive Gaussian noise on the normalised observation (then clipped to [-1, 1]); the rock
  CoM (x, z) the policy sees is an estimate: refreshed each step with probability 1 - dropout, with noise of
  ``rock_noise_std`` (m), else held. Logged raw values stay exact.
* Hydraulic supply (``realism.hydraulics``, off by default; :class:`PumpLimit`): the three cylinders share
  a pump of maximum flow Q_max and an engine of power P_max. The speeds the valves demand (after dead time
  and lag) are converted to flows Q_i = |v_i| A_i, A_i = bore area x count when extending, annulus area x count
  when retracting (machine config, rockrl.sim.excavator.ExcavatorParams); when sum Q_i > Q_max all speeds are
  scaled down by the same factor (a flow-sharing valve block: every function slows in proportion), and further
  when the hydraulic power sum p_i Q_i exceeds eta P_max, with p_i = F_i / A_i from the last measured cylinder
  force (kN) on the supplied side (a power-limited pump). p_i Q_i = F_i v_i where the cylinder works against
  its load; a cylinder whose load drives it (boom lowering, F_i v_i < 0) takes flow but no pump pressure.
  Simplifications: ideal pump and lines (no load-sensing margin, standby pressure or line losses; the pump
  pressure is per cylinder, as with one pump per function, not the highest load pressure of a single
  load-sensing pump), no regeneration, flow at a stroke end is still counted.
  Class figures of 65-70 t excavators (spec sheets): two main pumps of ~400-450 L/min each, net engine power
  ~300-350 kW, overall efficiency of axial-piston pumps ~0.85-0.9 (P_hydraulic = eta P_engine).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rockrl.util.errors import require, require_range
from rockrl.util.tensors import assign_rows_


@dataclass(frozen=True)
class RealismParams:
    """The sim-to-real features (``realism``; the values are in conf/realism/*.yaml)."""

    delay_steps: tuple  # control steps, (low, high)
    time_constant: tuple  # s, (low, high)
    noise_std: float
    rock_noise_std: float  # m
    rock_dropout: float
    hydraulics: "HydraulicParams | None"  # None = off (the paper: commanded speeds within the limits are met)

    @classmethod
    def from_cfg(cls, cfg) -> "RealismParams":
        act, obs = cfg.actuation, cfg.observation
        p = cls(delay_steps=require_range(act.delay_steps, "realism.actuation.delay_steps", int),
                time_constant=require_range(act.time_constant, "realism.actuation.time_constant", float),
                noise_std=float(obs.noise_std), rock_noise_std=float(obs.rock_noise_std),
                rock_dropout=float(obs.rock_dropout), hydraulics=HydraulicParams.from_cfg(cfg.hydraulics))
        require(p.delay_steps[0] >= 0, "realism.actuation.delay_steps", "must be >= 0", list(p.delay_steps))
        require(p.time_constant[0] >= 0, "realism.actuation.time_constant", "must be >= 0", list(p.time_constant))
        require(p.noise_std >= 0, "realism.observation.noise_std", "must be >= 0", p.noise_std)
        require(p.rock_noise_std >= 0, "realism.observation.rock_noise_std", "must be >= 0", p.rock_noise_std)
        require(0.0 <= p.rock_dropout <= 1.0, "realism.observation.rock_dropout", "must be in [0, 1]", p.rock_dropout)
        return p

    @property
    def active(self) -> bool:
        """Dead time, lag or observation noise on (the pump limit is ``hydraulics``, applied separately)."""
        return (self.delay_steps[1] > 0 or self.time_constant[1] > 0 or self.noise_std > 0
                or self.rock_noise_std > 0 or self.rock_dropout > 0)


@dataclass(frozen=True)
class HydraulicParams:
    """Pump limits shared by the three cylinders (see the module docstring)."""

    max_flow_lpm: float  # L/min, Q_max of the pumps together
    max_power_kw: float  # kW, P_max of the engine
    pump_efficiency: float  # -, hydraulic power / engine power

    @classmethod
    def from_cfg(cls, h) -> "HydraulicParams | None":
        """``realism.hydraulics`` -> params, or None when ``enabled: false``."""
        if not bool(h["enabled"]):
            return None
        p = cls(max_flow_lpm=float(h["max_flow_lpm"]), max_power_kw=float(h["max_power_kw"]),
                pump_efficiency=float(h["pump_efficiency"]))
        require(p.max_flow_lpm > 0, "realism.hydraulics.max_flow_lpm", "must be > 0 L/min", p.max_flow_lpm)
        require(p.max_power_kw > 0, "realism.hydraulics.max_power_kw", "must be > 0 kW", p.max_power_kw)
        require(0.0 < p.pump_efficiency <= 1.0, "realism.hydraulics.pump_efficiency", "must be in (0, 1]",
                p.pump_efficiency)
        return p


class PumpLimit:
    """Flow- and power-limited hydraulic supply: scales the demanded cylinder speeds [N, 3] (m/s) of each env
    by one factor min(1, Q_max / sum Q_i, eta P_max / sum p_i Q_i) (module docstring)."""

    def __init__(self, p: HydraulicParams, area_extend, area_retract, device):
        self.p = p
        self.area_extend = torch.as_tensor(area_extend, dtype=torch.float32, device=device)  # m^2, bore x count
        self.area_retract = torch.as_tensor(area_retract, dtype=torch.float32, device=device)  # m^2, annulus x count
        self.max_flow = p.max_flow_lpm / 60000.0  # m^3/s
        self.max_power = p.pump_efficiency * p.max_power_kw  # kW of hydraulic power

    @classmethod
    def for_machine(cls, p: HydraulicParams, machine, relief_pressure: float, device) -> "PumpLimit":
        """Areas from the machine's cylinder capacities: push = p_relief x bore area x count, pull = p_relief x
        annulus area x count (rockrl.sim.excavator.ExcavatorParams.from_cfg), so A = capacity / p_relief."""
        require(float(relief_pressure) > 0, "machine.relief_pressure", "must be > 0 Pa", relief_pressure)
        return cls(p, machine.force_limits_kN * 1e3 / float(relief_pressure),
                   machine.pull_force_limits_kN * 1e3 / float(relief_pressure), device)

    def flows(self, speed: torch.Tensor) -> torch.Tensor:
        """Oil flow into each cylinder (m^3/s), [N, 3]."""
        return speed.abs() * torch.where(speed >= 0, self.area_extend, self.area_retract)

    def power_kw(self, speed: torch.Tensor, force_kN: torch.Tensor) -> torch.Tensor:
        """Hydraulic power sum p_i Q_i (kW) [N]: F_i v_i where the cylinder drives its load, else 0."""
        return (force_kN * speed).clamp_min(0.0).sum(-1)

    def __call__(self, speed: torch.Tensor, force_kN: torch.Tensor) -> torch.Tensor:
        """Speeds the supply can deliver (m/s) for demanded ``speed`` under the last measured ``force_kN``."""
        flow = self.flows(speed).sum(-1)
        power = self.power_kw(speed, force_kN)
        scale = torch.ones_like(flow)
        scale = torch.where(flow > self.max_flow, self.max_flow / flow.clamp_min(1e-12), scale)
        scale = torch.where(power > self.max_power, torch.minimum(scale, self.max_power / power.clamp_min(1e-12)),
                            scale)
        return speed * scale.unsqueeze(-1)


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
        assign_rows_(self.delay, mask, delay)
        assign_rows_(self.alpha, mask, alpha.unsqueeze(-1))
        assign_rows_(self.buffer, mask, 0.0)
        assign_rows_(self.speed, mask, 0.0)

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
        assign_rows_(self.estimate, mask, noisy)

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

