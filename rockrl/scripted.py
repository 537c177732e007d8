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
DLS_DAMPING = 1.0  # m/m, damping of the pin Jacobian inverse (its entries are 0.5-10 m per m of stroke)


def pin_and_angle_rates_to_cylinder_speed(exc: Excavator, q: np.ndarray, pin_rate: np.ndarray,
                                           alpha_rate: float) -> np.ndarray:
    """Cylinder speeds (m/s) for a bucket-pin velocity (m/s, x-z) and bucket angle rate (rad/s).

    The pin moves with boom and arm only (a 2x2 Jacobian block), the bucket cylinder then sets the angle rate
    given what boom and arm already turn. A cylinder at a stroke end that would be driven further is frozen
    and the pin task is solved with the other one (damped least squares throughout).
    """
    J = exc.jacobian(q)
    lo, hi = exc.p.stroke_min, exc.p.stroke_max
    free = np.ones(2, dtype=bool)
    qdot = np.zeros(3)
    for _ in range(2):
        qdot[:2] = 0.0
        A = J[:2, :2][:, free]
        # damped least squares: the arm stretched out along the boom is a singular pose (both move the pin
        # the same way), where a plain inverse would chatter between full-speed commands of opposite sign
        qdot[:2][free] = A.T @ np.linalg.solve(A @ A.T + DLS_DAMPING**2 * np.eye(2), pin_rate)
        blocked = free & (((q[:2] >= hi[:2] - 1e-3) & (qdot[:2] > 0)) | ((q[:2] <= lo[:2] + 1e-3) & (qdot[:2] < 0)))
        if not blocked.any():
            break
        free &= ~blocked
        if not free.any():
            qdot[:2] = 0.0
            break
    qdot[2] = (alpha_rate - J[2, 0] * qdot[0] - J[2, 1] * qdot[1]) / J[2, 2]
    return qdot


def track_tip(exc: Excavator, q: np.ndarray, tip_target: np.ndarray, alpha_target: float, speed_limits: np.ndarray,
              gain: float = 4.0, alpha_gain: float = 3.0, max_pin_speed: float = 3.0) -> np.ndarray:
    """Normalised action in [-1, 1]^3 bringing the bucket tip to ``tip_target`` (x, z) at angle ``alpha_target``.

    Proportional control of the pin toward the pin position that puts the tip on its target at the target
    angle (saturated at ``max_pin_speed``), and of the bucket angle; each cylinder speed is clipped to its limit.
    """
    pin, alpha = exc.bucket_pose(q)
    pin_xz = np.array([pin[0], pin[2]])
    r = exc.p.tip_radius
    pin_target = np.asarray(tip_target, dtype=float) - r * np.array([np.cos(alpha_target), -np.sin(alpha_target)])
    v = gain * (pin_target - pin_xz)
    speed = np.linalg.norm(v)
    if speed > max_pin_speed:
        v *= max_pin_speed / speed
    w = float(np.clip(alpha_gain * wrap_angle(alpha_target - alpha), -1.0, 1.0))
    qdot = pin_and_angle_rates_to_cylinder_speed(exc, q, v, w)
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
        self.env = env
        self.num_envs = env.num_envs
        self.phase = np.zeros(self.num_envs, dtype=int)
        self.alpha_carry = level_bucket_angle(self.exc.p.tip_radius) - 0.25  # level mouth, tilted back so the rock rolls inward
        self.device = env.device

    @staticmethod
    def dig_angle(tip_x: float) -> float:
        """Bucket angle (rad) for entering the soil at tip x: the angle the linkage can hold with the tip at the
        surface there (far: tip pointing down, mouth facing the machine; near: curled), from a scan of the
        CAT 365 workspace at ground level (about 0.2 rad at x = -9 m, 1.8 rad at -12 m)."""
        return float(np.clip(0.2 + 0.53 * (-9.0 - tip_x), 0.3, 1.8))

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
            tip = self.exc.forward_kinematics(q)["bucket_tip"]  # cutting edge (x, z), base frame
            ph = self.phase[e]
            if ph == APPROACH:
                target = np.array([rock[0] - self.rock_r - 0.4, self.surface_z + 0.15])
                a = track_tip(self.exc, q, target, self.dig_angle(target[0]), self.speed_limits)
                if np.linalg.norm(tip - target) < 0.25:
                    ph = SCOOP
            elif ph == SCOOP:
                target = np.array([rock[0] + 0.6, self.surface_z - 0.12])
                # curl progressively as the tip passes under the rock
                progress = np.clip((tip[0] - (rock[0] - self.rock_r - 0.4)) / (2 * self.rock_r + 0.4), 0.0, 1.0)
                alpha_dig = self.dig_angle(tip[0])
                alpha_t = alpha_dig + progress * wrap_angle(self.alpha_carry - alpha_dig)
                a = track_tip(self.exc, q, target, alpha_t, self.speed_limits, max_pin_speed=1.0)
                in_bucket = np.linalg.norm(rock - bucket_centre) < 0.8
                if tip[0] > rock[0] + 0.3 or (in_bucket and tip[0] > rock[0]):
                    ph = CARRY
            else:
                # tip target that puts the rock (which sits near the cavity centre) on the goal
                offset = tip - bucket_centre if np.linalg.norm(rock - bucket_centre) > 1.5 else tip - rock
                target = goal + offset
                a = track_tip(self.exc, q, target, self.alpha_carry, self.speed_limits, gain=2.0, max_pin_speed=1.5)
            self.phase[e] = ph
            out[e] = a
        return np.clip(out, -1.0, 1.0)

    def __call__(self, td):
        obs = td.get("observation").detach().cpu().numpy()
        # a new episode starts where the env's step counter is 0 (after a full or masked reset)
        self.reset((self.env.step_count == 0).detach().cpu().numpy())
        td.set("action", torch.as_tensor(self.act_numpy(obs), dtype=torch.float32, device=td.device))
        return td
