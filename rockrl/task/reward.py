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

Beyond the paper (both off by default, so the paper's reward is unchanged):

- ``failure_penalty`` P >= 0: the term ``failure`` = -P, once, on the step where an episode fails (the rock
  left the workspace, the sim faulted, or the time limit came without C_goal); 0 on every other step.
- ``CurriculumSchedule``: delta_prox shrinks linearly with training env steps from a loose start to the
  paper's value (a shaped C_goal that a fresh policy can hit); evaluation always uses ``task.delta_prox``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rockrl.util.cfg import cfg_get
from rockrl.util.errors import require

PAPER_TERM_NAMES = ("distance_x", "distance_z", "energy", "action_rate", "tilt", "goal")
TERM_NAMES = PAPER_TERM_NAMES + ("failure",)  # the env's ("reward_terms", k); failure: rockrl.task.reward.failure_term


@dataclass(frozen=True)
class RewardParams:
    w1: float = 13.0
    w2: float = 8.0
    w3: float = 3.0 * 200.0**2
    w4: float = 12.0
    w5: float = 1.0
    goal_reward: float = 5.0
    delta_prox: float = 0.2
    delta_tilt: float = 0.1
    failure_penalty: float = 0.0  # beyond the paper (0 = paper): subtracted once when an episode fails

    @classmethod
    def from_cfg(cls, task) -> "RewardParams":
        kw = {}
        for name in cls.__dataclass_fields__:
            val = task.get(name) if hasattr(task, "get") else getattr(task, name, None)
            if val is None and name == "failure_penalty":  # configs saved before the option existed
                val = cls.failure_penalty
            require(val is not None, f"task.{name}", "missing")
            try:
                val = float(val)
            except (TypeError, ValueError):
                require(False, f"task.{name}", "must be a number", val)
            kw[name] = val
        for w in ("w1", "w2", "w3", "w4", "w5"):
            require(kw[w] > 0.0, f"task.{w}", "must be > 0", kw[w])
        require(kw["delta_prox"] > 0.0, "task.delta_prox", "must be > 0", kw["delta_prox"])
        require(kw["delta_tilt"] > 0.0, "task.delta_tilt", "must be > 0", kw["delta_tilt"])
        require(kw["failure_penalty"] >= 0.0, "task.failure_penalty", "must be >= 0 (a magnitude; it is subtracted)",
                kw["failure_penalty"])
        return cls(**kw)


def goal_condition(rock_xz: torch.Tensor, goal_xz: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor,
                   delta_prox: float, delta_tilt: float) -> torch.Tensor:
    """C_goal (bool, shape [N]): rock CoM within delta_prox of the goal in x and z, cabin within delta_tilt."""
    close = ((rock_xz - goal_xz).abs() < delta_prox).all(dim=-1)
    level = (pitch.abs() < delta_tilt) & (roll.abs() < delta_tilt)
    return close & level


def paper_reward(rock_xz: torch.Tensor, goal_xz: torch.Tensor, action: torch.Tensor, prev_action: torch.Tensor,
                 force_kN: torch.Tensor, pitch: torch.Tensor, roll: torch.Tensor, p: RewardParams):
    """Per-step reward of the paper. Returns (reward [N], terms {name: [N]}, c_goal [N] bool).

    The terms are signed contributions (penalties negative) and sum exactly to the reward.
    """
    d = rock_xz - goal_xz
    c_goal = goal_condition(rock_xz, goal_xz, pitch, roll, p.delta_prox, p.delta_tilt)
    terms = {
        "distance_x": -(d[..., 0] ** 2) / p.w1,
        "distance_z": -(d[..., 1] ** 2) / p.w2,
        "energy": -((action * force_kN) ** 2).sum(-1) / p.w3,
        "action_rate": -((action - prev_action) ** 2).sum(-1) / p.w4,
        "tilt": -(pitch**2 + roll**2) / p.w5,
        "goal": c_goal.to(rock_xz.dtype) * p.goal_reward,
    }
    reward = sum(terms[k] for k in PAPER_TERM_NAMES)
    return reward, terms, c_goal


def failure_term(failed: torch.Tensor, penalty: float) -> torch.Tensor:
    """The ``failure`` reward term [N]: -penalty where ``failed`` (bool [N]), else 0."""
    return -float(penalty) * failed.to(torch.float32)


@dataclass(frozen=True)
class CurriculumSchedule:
    """Goal-tolerance curriculum: delta_prox(frames) goes linearly from ``start_delta_prox`` at 0 env steps
    to ``end_delta_prox`` (the paper's task.delta_prox) at ``steps`` env steps (all envs together), then stays.

    Linear in env steps rather than gated on the success rate: it is deterministic, resumes exactly from
    the frame count of a checkpoint, and cannot stall at a loose tolerance.
    """

    start_delta_prox: float = 0.6  # m
    end_delta_prox: float = 0.2  # m
    steps: int = 5_000_000  # env steps

    def __call__(self, frames: int) -> float:
        """delta_prox (m) after ``frames`` env steps."""
        frac = min(max(float(frames) / self.steps, 0.0), 1.0)
        return self.start_delta_prox + frac * (self.end_delta_prox - self.start_delta_prox)

    @classmethod
    def from_cfg(cls, task) -> "CurriculumSchedule | None":
        """From ``task.curriculum`` (enabled, start_delta_prox, steps) and ``task.delta_prox``; None when off."""
        cur = cfg_get(task, "curriculum")
        if cur is None or not bool(cfg_get(cur, "enabled", False)):
            return None
        start, steps = float(cfg_get(cur, "start_delta_prox", cls.start_delta_prox)), cfg_get(cur, "steps", cls.steps)
        end = float(cfg_get(task, "delta_prox", cls.end_delta_prox))
        require(start >= end, "task.curriculum.start_delta_prox", f"must be >= task.delta_prox={end} m (it shrinks)", start)
        require(isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1, "task.curriculum.steps",
                "must be an integer >= 1 (env steps)", steps)
        return cls(start_delta_prox=start, end_delta_prox=end, steps=int(steps))
