"""A hand-written capture-and-lift controller that sees only the policy's observation.

It is a sanity reference for the env (a task a simple strategy can solve) and a baseline for the learned
policy. It knows the machine's kinematics (as an operator knows the machine), not the rock's shape or mass.

Strategy, per env (a small state machine on the bucket-tip pose, tracked by resolved-rate control through
the analytic linkage Jacobian):

1. APPROACH: tip to just beyond the rock (far side, -x) at the soil surface, mouth facing the machine.
2. SCOOP:    drag the tip under the rock toward the machine, slightly below the surface, while curling.
3. CARRY:    curl to a level-and-back-tilted bucket and move so that the rock's CoM reaches the goal;
             near the goal the commands fade out (proportional control), so the rock is not thrown.
"""

from __future__ import annotations

import numpy as np
import torch

from rockrl.sim.excavator import Excavator

APPROACH, SCOOP, CARRY = 0, 1, 2


def pose_rate_to_cylinder_speed(exc: Excavator, q: np.ndarray, pose_rate: np.ndarray) -> np.ndarray:
    """Cylinder speeds (m/s) that move (pin_x, pin_z, alpha) at ``pose_rate`` (m/s, m/s, rad/s)."""
    J = exc.jacobian(q)
    return np.linalg.lstsq(J, pose_rate, rcond=None)[0]


def track_tip(exc: Excavator, q: np.ndarray, tip_target: np.ndarray, alpha_target: float, speed_limits: np.ndarray,
              gain: float = 2.0, alpha_gain: float = 1.5, max_tip_speed: float = 0.8) -> np.ndarray:
    """Normalised action in [-1, 1]^3 driving the bucket tip to ``tip_target`` (x, z) with angle ``alpha_target``.

    Proportional in task space, saturated at ``max_tip_speed``; each cylinder speed is clipped to its limit.
    """
    pin, alpha = exc.bucket_pose(q)
    pin_xz = np.array([pin[0], pin[2]])
    r = exc.p.tip_radius
    pin_target = tip_target - r * np.array([np.cos(alpha_target), -np.sin(alpha_target)])
    v = gain * (pin_target - pin_xz)
    speed = np.linalg.norm(v)
    if speed > max_tip_speed:
        v *= max_tip_speed / speed
    w = np.clip(alpha_gain * wrap_angle(alpha_target - alpha), -0.6, 0.6)
    qdot = pose_rate_to_cylinder_speed(exc, q, np.array([v[0], v[1], w]))
    return np.clip(qdot / speed_limits, -1.0, 1.0)


def level_bucket_angle(tip_radius: float) -> float:
    """Bucket angle alpha (rad, frame B about +y) at which the mouth (strike plane) faces straight up."""
    from rockrl.assets import bucket_profile

    prof = bucket_profile(tip_radius)
    strike = np.asarray(prof.mouth_top, float) - np.asarray(prof.tip, float)  # (x_B, z_B)
    n = np.array([-strike[1], strike[0]])  # perpendicular to the strike line
    if n[1] < 0:
        n = -n  # out of the mouth: toward +z_B
    # normal in base = n_x x_B + n_z z_B with x_B = (cos a, -sin a), z_B = (sin a, cos a): zero x-component
    return float(np.arctan2(-n[0], n[1]))


def wrap_angle(a: float) -> float:
    """Angle difference wrapped to (-pi, pi]."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


class ScriptedCapturePolicy:
    """Callable on a TensorDict with ``observation`` (batched); writes ``action``. Needs the env for the
    observation ranges and the machine model; keeps one phase per env (reset it with :meth:`reset`)."""

    def __init__(self, env, surface_z: float | None = None, rock_radius_guess: float = 0.5):
        self.exc = Excavator(env.world.machine)
        self.lo = env.obs_lo.detach().cpu().numpy().astype(float)
        self.hi = env.obs_hi.detach().cpu().numpy().astype(float)
        self.speed_limits = np.asarray(env.world.machine.speed_limits, dtype=float)
        self.surface_z = env.world.surface_z if surface_z is None else surface_z
        self.rock_r = rock_radius_guess
        self.num_envs = env.num_envs
        self.phase = np.zeros(self.num_envs, dtype=int)
        self.alpha_dig = np.pi / 2 + 0.35  # tip pointing down, slightly away from the machine, mouth facing it
        self.alpha_carry = level_bucket_angle(self.exc.p.tip_radius) - 0.25  # level mouth, tilted back so the rock rolls inward
        self.device = env.device

    def reset(self, mask=None):
        if mask is None:
            self.phase[:] = APPROACH
        else:
            self.phase[np.asarray(mask, dtype=bool).reshape(-1)] = APPROACH

    def denormalise(self, obs: np.ndarray) -> np.ndarray:
        return self.lo + (obs + 1.0) * 0.5 * (self.hi - self.lo)

    def act_numpy(self, obs: np.ndarray) -> np.ndarray:
        raw = self.denormalise(np.asarray(obs, dtype=float).reshape(-1, 17))
        out = np.zeros((raw.shape[0], 3))
        for e, o in enumerate(raw):
            q, rock, goal = o[0:3], o[11:13], o[13:15]
            bucket_centre = o[9:11]
            pin, alpha = self.exc.bucket_pose(q)
            pin_xz = np.array([pin[0], pin[2]])
            tip = pin_xz + self.exc.p.tip_radius * np.array([np.cos(alpha), -np.sin(alpha)])
            ph = self.phase[e]
            if ph == APPROACH:
                target = np.array([rock[0] - self.rock_r - 0.35, self.surface_z + 0.05])
                a = track_tip(self.exc, q, target, self.alpha_dig, self.speed_limits)
                if np.linalg.norm(tip - target) < 0.2:
                    ph = SCOOP
            elif ph == SCOOP:
                target = np.array([rock[0] + 0.6, self.surface_z - 0.12])
                # curl progressively as the tip passes under the rock
                progress = np.clip((tip[0] - (rock[0] - self.rock_r)) / (2 * self.rock_r), 0.0, 1.0)
                alpha_t = self.alpha_dig + progress * (0.5 * (self.alpha_dig + self.alpha_carry) - self.alpha_dig)
                a = track_tip(self.exc, q, target, alpha_t, self.speed_limits, max_tip_speed=0.6)
                in_bucket = np.linalg.norm(rock - bucket_centre) < 0.9
                if tip[0] > rock[0] + 0.2 or (in_bucket and progress > 0.8):
                    ph = CARRY
            else:
                # tip target that puts the rock (which sits near the cavity centre) on the goal
                offset = tip - bucket_centre if np.linalg.norm(rock - bucket_centre) > 1.5 else tip - rock
                target = goal + offset
                a = track_tip(self.exc, q, target, self.alpha_carry, self.speed_limits, gain=1.2, max_tip_speed=0.7)
            self.phase[e] = ph
            out[e] = a
        return np.clip(out, -1.0, 1.0)

    def __call__(self, td):
        obs = td.get("observation").detach().cpu().numpy()
        done = td.get("done", None)
        if done is not None:
            self.reset(done.detach().cpu().numpy().reshape(-1))
        td.set("action", torch.as_tensor(self.act_numpy(obs), dtype=torch.float32, device=td.device))
        return td
