"""The paper's reward (section 3.6) as small pure torch functions.

    r_t = r_guidance + r_goal
    r_guidance = -(x_r - x_g)^2 / w1 - (z_r - z_g)^2 / w2 - ||a_t (.) f_t||^2 / w3
                 - ||a_t - a_{t-1}||^2 / w4 - (theta^2 + phi^2) / w5
    r_goal = goal_reward  if C_goal else 0
    C_goal = C_proximity and C_tilting
    C_proximity = |x_r - x_g| < delta_prox and |z_r - z_g| < delta_prox
    C_tilting = |theta| < delta_tilt and |phi| < delta_tilt

a is the normalised action in [-1, 1], f the cylinder forces in kN, positions in m (base frame), angles in
rad. Paper values (conf/task/paper.yaml): w = (13, 8, 3*200^2, 12, 1), goal_reward 5, delta_prox 0.2 m,
delta_tilt 0.1 rad.

The energy term, two readings (``task.energy``):

- ``literal`` (task=paper, the default): ||a (.) f||^2 / w3 with a the normalised action, the formula as printed.
- ``power``: ||a (.) v_max (.) f||^2 / w3 with v_max = task.action_scale (m/s), i.e. a_t read as the joint speed in
  m/s: each entry is a cylinder's commanded power in kW. The paper's text supports this reading: section 3.7 defines
  the action as "a_t = [v_boom, v_arm, v_bucket]^T, ... the joint speed of the boom, arm, and bucket" (normalised
  commands "are then scaled by the maximum speed limits"), and says the third term "penalizes energy usage by
  minimizing the product of joint forces and speeds" — force times speed is power, which needs the speed, not a
  unitless fraction of its limit. The weights "normalize the associated penalty terms": w4 = 12 = 3 * 2^2 is the
  largest ||a_t - a_{t-1}||^2 of three actions in [-1, 1], and w3 = 3 * 200^2 is the same normaliser for three
  powers of ~200 kW (the scripted controller's peak per cylinder on the CAT 365). Read literally, a full boom
  command holding the ~880 kN boom load costs 880^2 / 1.2e5 = 6.5 per step, more than the goal pays (5), so standing
  still is a strong local optimum; read as power it costs (0.3 * 880)^2 / 1.2e5 = 0.58. The per-episode sums of
  both readings are reported whichever one the reward uses (rockrl.task.env: term_energy_literal, term_energy_power).

Beyond the paper (all off by default, so the paper's reward is unchanged):

- ``failure_penalty`` P >= 0: the term ``failure`` = -P, once, on the step where an episode fails (the rock
  left the workspace, the sim faulted, or the time limit came without C_goal); 0 on every other step.
- ``goal_centre_reward`` G >= 0: the term ``centre`` = G (1 - max(|x_r - x_g|, |z_r - z_g|) / delta_prox) on every
  step with C_goal, else 0: a pyramid over C_proximity's box, G at the goal, 0 on the box's edge. Why: inside the box
  the paper's distance terms are negligible (-0.0045 per step at 0.15 m against the goal's +5), so every point of
  the box pays alike and a policy learns to stop where it enters, on the edge; success is judged at the last step
  only, so an edge that a little drift leaves fails (RESULTS.md, run C). Not potential-based: it moves the optimum
  to the box's centre, which is where the judged criterion is most robust. Not in ``return_paper``.
- ``CurriculumSchedule``: the training goal tolerance. delta_prox shrinks linearly with training env steps from a
  loose start (a shaped C_goal that a fresh policy can hit, ``task.curriculum``) to the training tolerance, and/or
  is a tighter one than the judged (``task.train_delta_prox``: a policy drawn to the edge of the box that pays then
  aims inside the paper's); validation and evaluation always use ``task.delta_prox``.
- ``ShapingParams`` (``task.shaping``): potential-based shaping (Ng, Harada & Russell 1999), the separate term
  ``shaping`` = gamma Phi(s') - Phi(s) with Phi(s) = -bucket_coef |bucket centre - rock CoM| - goal_coef
  |rock CoM - goal| (x-z plane, m), from the simulated state only. Why: the paper's distance terms depend on the
  rock alone, so a fresh policy's bucket can wander a whole episode without any change in its reward; Phi pays for
  approaching the rock first. Potential-based, it leaves the optimal policies of the paper's reward unchanged
  (gamma is PPO's discount). Episode ends: the env only truncates (time limit, workspace, fault) and PPO bootstraps
  V(s') there, so the standard form with the actual s' is the one that keeps that invariance (Phi(terminal) = 0
  would be right for a true termination, which this task has none of). The discounted sum of the shaping terms of
  an episode of T steps telescopes to gamma^T Phi(s_T) - Phi(s_0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from rockrl.util.errors import require

PAPER_TERM_NAMES = ("distance_x", "distance_z", "energy", "action_rate", "tilt", "goal")
TERM_NAMES = PAPER_TERM_NAMES + ("failure", "shaping", "centre")  # the env's ("reward_terms", k): they sum to the reward
ENERGY_READINGS = ("literal", "power")  # task.energy


@dataclass(frozen=True)
class RewardParams:
    """The reward's weights and thresholds (``task``; the values are in conf/task/*.yaml)."""

    w1: float
    w2: float
    w3: float
    w4: float
    w5: float
    goal_reward: float
    delta_prox: float
    delta_tilt: float
    failure_penalty: float  # beyond the paper (0 = paper): subtracted once when an episode fails
    goal_centre_reward: float  # beyond the paper (0 = paper): the centre term's peak per step (module docstring)
    energy: str  # the energy term's reading: literal (paper, a normalised) | power (a in m/s)

    @classmethod
    def from_cfg(cls, task) -> "RewardParams":
        kw = {}
        energy = task.energy
        require(energy in ENERGY_READINGS, "task.energy", f"must be one of {', '.join(ENERGY_READINGS)}", energy)
        for name in cls.__dataclass_fields__:
            if name == "energy":
                continue
            val = task.get(name)
            require(val is not None, f"task.{name}", "missing")
            try:
                val = float(val)
            except (TypeError, ValueError):
                require(False, f"task.{name}", "must be a number", val)
            kw[name] = val
        for w in ("w1", "w2", "w3", "w4", "w5"):
            require(math.isfinite(kw[w]) and kw[w] > 0.0, f"task.{w}", "must be > 0 (it divides a penalty)", kw[w])
        require(kw["delta_prox"] > 0.0, "task.delta_prox", "must be > 0 m", kw["delta_prox"])
        require(kw["delta_tilt"] > 0.0, "task.delta_tilt", "must be > 0 rad", kw["delta_tilt"])
        require(kw["failure_penalty"] >= 0.0, "task.failure_penalty", "must be >= 0 (a magnitude; it is subtracted)",
                kw["failure_penalty"])
        require(kw["goal_centre_reward"] >= 0.0, "task.goal_centre_reward", "must be >= 0 (0 = the paper)",
                kw["goal_centre_reward"])
        return cls(**kw, energy=str(energy))


def goal_condition(rock_xz: torch.Tensor, goal_xz: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor,
                   delta_prox: float, delta_tilt: float) -> torch.Tensor:
    """C_goal (bool, shape [N]): rock CoM within delta_prox of the goal in x and z, cabin within delta_tilt."""
    close = ((rock_xz - goal_xz).abs() < delta_prox).all(dim=-1)
    level = (pitch.abs() < delta_tilt) & (roll.abs() < delta_tilt)
    return close & level


def energy_readings(action: torch.Tensor, force_kN: torch.Tensor, action_scale: torch.Tensor | None,
                    w3: float) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The energy term [N] in both readings (module docstring): (literal -||a (.) f||^2 / w3, power
    -||a (.) v_max (.) f||^2 / w3 with v_max = ``action_scale`` in m/s [3]; None without it)."""
    literal = -((action * force_kN) ** 2).sum(-1) / w3
    power = None if action_scale is None else -((action * action_scale * force_kN) ** 2).sum(-1) / w3
    return literal, power


def paper_reward(rock_xz: torch.Tensor, goal_xz: torch.Tensor, action: torch.Tensor, prev_action: torch.Tensor,
                 force_kN: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor, p: RewardParams,
                 action_scale: torch.Tensor | None = None):
    """Per-step reward of the paper. Returns (reward [N], terms {name: [N]}, c_goal [N] bool).

    The terms are signed contributions (penalties negative) and sum exactly to the reward. ``action_scale``
    (m/s per unit action, [3]) is needed for ``p.energy == "power"``.
    """
    d = rock_xz - goal_xz
    c_goal = goal_condition(rock_xz, goal_xz, pitch, roll, p.delta_prox, p.delta_tilt)
    literal, power = energy_readings(action, force_kN, action_scale, p.w3)
    if p.energy == "power":
        require(power is not None, "task.energy", "power needs the action scale (task.action_scale, m/s)", p.energy)
    terms = {
        "distance_x": -(d[..., 0] ** 2) / p.w1,
        "distance_z": -(d[..., 1] ** 2) / p.w2,
        "energy": power if p.energy == "power" else literal,
        "action_rate": -((action - prev_action) ** 2).sum(-1) / p.w4,
        "tilt": -(pitch**2 + roll**2) / p.w5,
        "goal": c_goal.to(rock_xz.dtype) * p.goal_reward,
    }
    reward = sum(terms[k] for k in PAPER_TERM_NAMES)
    return reward, terms, c_goal


def centre_term(rock_xz: torch.Tensor, goal_xz: torch.Tensor, c_goal: torch.Tensor, p: RewardParams) -> torch.Tensor:
    """The ``centre`` reward term [N]: p.goal_centre_reward (1 - max(|dx|, |dz|) / p.delta_prox) where C_goal
    (``c_goal``, bool [N]), else 0; positions [N, 2] in m. Zero on C_proximity's edge, so the goal reward stays
    the paper's step there."""
    if not p.goal_centre_reward:
        return torch.zeros_like(rock_xz[..., 0])
    depth = 1.0 - (rock_xz - goal_xz).abs().amax(dim=-1) / p.delta_prox  # 1 at the goal, 0 on the edge
    return p.goal_centre_reward * c_goal.to(rock_xz.dtype) * depth.clamp_min(0.0)


def failure_term(failed: torch.Tensor, penalty: float) -> torch.Tensor:
    """The ``failure`` reward term [N]: -penalty where ``failed`` (bool [N]), else 0."""
    return -float(penalty) * failed.to(torch.float32)


@dataclass(frozen=True)
class CurriculumSchedule:
    """The training goal tolerance: delta_prox(frames) goes linearly from ``start_delta_prox`` at 0 env steps
    to ``end_delta_prox`` (task.train_delta_prox, else the paper's task.delta_prox) at ``steps`` env steps (all envs
    together), then stays. Without the curriculum but with task.train_delta_prox it is that tolerance throughout.

    Linear in env steps rather than gated on the success rate: it is deterministic, resumes exactly from
    the frame count of a checkpoint, and cannot stall at a loose tolerance.
    """

    start_delta_prox: float  # m
    end_delta_prox: float  # m
    steps: int  # env steps

    def __call__(self, frames: int) -> float:
        """delta_prox (m) after ``frames`` env steps."""
        frac = min(max(float(frames) / self.steps, 0.0), 1.0)
        return self.start_delta_prox + frac * (self.end_delta_prox - self.start_delta_prox)

    @classmethod
    def from_cfg(cls, task) -> "CurriculumSchedule | None":
        """From ``task.curriculum`` (enabled, start_delta_prox, steps), ``task.train_delta_prox`` and
        ``task.delta_prox``; None when the training tolerance is the paper's throughout (both off). The curriculum's
        values are checked whether it is on or not (config.validate calls this)."""
        cur = task.curriculum
        train = task.get("train_delta_prox")
        end = float(task.delta_prox if train is None else train)
        require(0.0 < end <= float(task.delta_prox), "task.train_delta_prox",
                f"must be in (0, task.delta_prox={task.delta_prox}] m (null = task.delta_prox)", train)
        start, steps = float(cur.start_delta_prox), cur.steps
        require(start >= end, "task.curriculum.start_delta_prox",
                f"must be >= the training tolerance {end} m (it shrinks to it)", start)
        require(isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1, "task.curriculum.steps",
                "must be an integer >= 1 (env steps)", steps)
        if not bool(cur.enabled):
            return None if train is None else cls(start_delta_prox=end, end_delta_prox=end, steps=1)
        return cls(start_delta_prox=start, end_delta_prox=end, steps=int(steps))


@dataclass(frozen=True)
class ShapingParams:
    """Potential-based shaping (``task.shaping``; module docstring): Phi(s) = -bucket_coef |bucket - rock|
    - goal_coef |rock - goal| (x-z, m); the term is gamma Phi(s') - Phi(s)."""

    bucket_coef: float  # per m of bucket centre to rock CoM
    goal_coef: float  # per m of rock CoM to goal
    gamma: float  # PPO's discount (task.shaping.gamma: null = ppo.gamma)

    def potential(self, bucket_xz: torch.Tensor, rock_xz: torch.Tensor, goal_xz: torch.Tensor) -> torch.Tensor:
        """Phi(s) [N] from positions [N, 2] (base frame x, z; m)."""
        phi = -self.bucket_coef * (bucket_xz - rock_xz).norm(dim=-1)
        if self.goal_coef:
            phi = phi - self.goal_coef * (rock_xz - goal_xz).norm(dim=-1)
        return phi

    def term(self, phi_next: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        """The ``shaping`` reward term [N]: gamma Phi(s') - Phi(s)."""
        return self.gamma * phi_next - phi

    @classmethod
    def from_cfg(cls, task, ppo) -> "ShapingParams | None":
        """From ``task.shaping`` (enabled, bucket_coef, goal_coef, gamma; gamma null = ``ppo.gamma``); None when off.
        The values are checked whether it is on or not (config.validate calls this)."""
        sh = task.shaping
        kw = {}
        for name in ("bucket_coef", "goal_coef"):
            val = sh[name]
            require(isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val) and val >= 0,
                    f"task.shaping.{name}", "must be a number >= 0", val)
            kw[name] = float(val)
        gamma = ppo.gamma if sh.gamma is None else sh.gamma
        require(isinstance(gamma, (int, float)) and 0.0 < float(gamma) <= 1.0, "task.shaping.gamma",
                "must be in (0, 1] (null = ppo.gamma)", gamma)
        return cls(gamma=float(gamma), **kw) if bool(sh.enabled) else None
