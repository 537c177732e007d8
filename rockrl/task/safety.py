"""Safety and effort metrics of an episode (evaluation diagnostics, not in the reward), small pure torch functions.

Per control step (the env accumulates them per episode, rockrl.task.env; evaluate reports them):

| function                    | quantity                                                              | unit |
|-----------------------------|-----------------------------------------------------------------------|------|
| ``cylinder_power_kW``       | sum over cylinders of abs(F_i v_i): gross mechanical power at the rods | kW   |
| ``relief_force_ratio``      | max over cylinders of F/F_push (F > 0) or abs(F)/F_pull (F < 0)        | -    |
| ``bucket_speed_near_cabin`` | bucket-centre speed while within ``radius`` of the swing pin, else 0   | m/s  |
| ``rock_thrown_speed``       | min(rock speed, rock speed relative to the bucket's motion at its CoM) | m/s  |

A rock is thrown in an episode where ``rock_thrown_speed`` exceeds task.rock_thrown_speed at some step: the rock
moves fast *and* fast against the bucket, i.e. it leaves the bucket (flung by a sudden stop, or falling out) or is
knocked away. The rock's speed alone would also count a rock carried in the bucket at full arm speed (~4 m/s at
the bucket's back under a full-speed arm pull), and the relative speed alone a rock at rest while the bucket
swings past it (the bucket's rigid-body field, extrapolated to a far rock, is no speed of anything).

Energy used = sum of ``cylinder_power_kW`` x control dt (kJ): the rectangle rule at the control rate on the
executed cylinder speeds and forces. Negative work (a load lowered on a cylinder) counts as used, not
recovered: in a conventional (non-regenerative) valve circuit it is throttled to heat across the meter-out
orifice. The relief valves crack at a ratio of 1 / (1 + machine.relief_override) and a stalled cylinder holds 1, the
setting (rockrl.sim.excavator, "Relief valves"); the observed forces are capped there, so the ratio never exceeds 1.
"""

from __future__ import annotations

import torch


def cylinder_power_kW(force_kN: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Gross mechanical power [N] (kW = kN m/s) from cylinder forces (kN) and executed speeds (m/s), [N, 3]."""
    return (force_kN * speed).abs().sum(-1)


def relief_force_ratio(force_kN: torch.Tensor, push_limit_kN: torch.Tensor, pull_limit_kN: torch.Tensor) -> torch.Tensor:
    """Largest cylinder force as a fraction of its relief capacity [N]; limits are positive magnitudes, [3]."""
    ratio = torch.where(force_kN >= 0, force_kN / push_limit_kN, -force_kN / pull_limit_kN)
    return ratio.max(dim=-1).values


def bucket_speed_near_cabin(bucket_pos: torch.Tensor, prev_bucket_pos: torch.Tensor, dt: float,
                            radius: float) -> torch.Tensor:
    """Bucket-centre speed (m/s) over the last control step [N] where the centre is now within ``radius`` (m) of
    the swing pin (the base-frame origin), else 0. Positions [N, 3] in the base frame, ``dt`` in s."""
    speed = (bucket_pos - prev_bucket_pos).norm(dim=-1) / dt
    near = bucket_pos.norm(dim=-1) < radius
    return torch.where(near, speed, torch.zeros_like(speed))


def rock_thrown_speed(rock_pos: torch.Tensor, rock_vel: torch.Tensor, pin_pos: torch.Tensor, pin_vel: torch.Tensor,
                      bucket_omega: torch.Tensor) -> torch.Tensor:
    """min(|v_rock|, |v_rock - (v_pin + omega x (x_rock - x_pin))|) [N] (m/s): the speed by which a rock counts as
    thrown (module docstring). All [N, 3] in one frame (the world's): the rock's CoM position (m) and velocity (m/s),
    the bucket pin's position (m) and velocity (m/s), the bucket's angular velocity (rad/s)."""
    carried = pin_vel + torch.linalg.cross(bucket_omega, rock_pos - pin_pos, dim=-1)
    return torch.minimum(rock_vel.norm(dim=-1), (rock_vel - carried).norm(dim=-1))
