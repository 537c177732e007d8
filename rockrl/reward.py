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
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rockrl.errors import require

TERM_NAMES = ("distance_x", "distance_z", "energy", "action_rate", "tilt", "goal")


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

    @classmethod
    def from_cfg(cls, task) -> "RewardParams":
        kw = {}
        for name in cls.__dataclass_fields__:
            val = task.get(name) if hasattr(task, "get") else getattr(task, name, None)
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
    reward = sum(terms[k] for k in TERM_NAMES)
    return reward, terms, c_goal
