"""A hand-written capture-and-lift controller that sees only the policy's observation.

It is a sanity reference for the env (a task a simple strategy can solve) and a baseline for the learned
policy. It knows the machine (linkage kinematics, where the cabin tilts about: as an operator knows the
machine), not the rock's shape or mass, and reads the rock and goal positions from the observation.

The observation is in the tilted base frame; the soil is level in the world frame. The controller maps
positions to the world frame with the observed pitch (a rotation about +y through the tilt pivot under the
swing pin), plans there, and maps targets back. Bucket attitude is the tip angle phi: the angle of the
pin-to-tip direction from straight down, positive toward the machine (+x); frame-B angle alpha = pi/2 - phi.

Strategy, per env (a state machine on the bucket-tip pose, tracked by resolved-rate control through the
analytic linkage Jacobian):

1. APPROACH: tip above the soil just beyond the rock's far side (-x), pointing down.
2. DESCEND:  tip straight down to the digging depth there.
3. DRAG:     tip toward the machine at the digging depth, under the rock; the tip angle follows what the
             linkage can hold at ground level there (``ground_tip_angle_limits``), so the cutting edge leads
             with a 35-55 deg attack angle and the mouth faces the motion.
4. CURL:     once the tip is past the rock centre, curl the bucket to a level-and-back-tilted mouth while
             lifting out of the soil (the rock rolls into the cavity).
5. CARRY:    move so that the rock's CoM reaches the goal; near it the commands fade out (proportional
             control), so the rock is not thrown.
"""

from __future__ import annotations

import numpy as np
import torch

from rockrl.sim.excavator import Excavator

APPROACH, DESCEND, DRAG, CURL, CARRY = 0, 1, 2, 3, 4
PHASES = ("approach", "descend", "drag", "curl", "carry")
DLS_DAMPING = 1.0  # m/m, damping of the pin Jacobian inverse (its entries are 0.5-10 m per m of stroke)


def pin_and_angle_rates_to_cylinder_speed(exc: Excavator, q: np.ndarray, pin_rate: np.ndarray,
                                           alpha_rate, jac: np.ndarray | None = None) -> np.ndarray:
    """Cylinder speeds (m/s) for a bucket-pin velocity (m/s, x-z) and bucket angle rate (rad/s).

    The pin moves with boom and arm only (a 2x2 Jacobian block), the bucket cylinder then sets the angle rate
    given what boom and arm already turn. A cylinder at a stroke end that would be driven further is frozen
    and the pin task is solved with the other one (damped least squares throughout).

    One configuration (q (3,), pin_rate (2,), alpha_rate scalar -> (3,)) or n at once (q (n, 3), pin_rate
    (n, 2), alpha_rate (n,) -> (n, 3)); ``jac`` (n, 3, 3) is ``exc.jacobian_batch(q)`` if already known.
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    q = q.reshape(-1, 3)
    n = len(q)
    J = exc.jacobian_batch(q) if jac is None else jac
    pin_rate = np.broadcast_to(np.asarray(pin_rate, dtype=np.float64), (n, 2))
    alpha_rate = np.broadcast_to(np.asarray(alpha_rate, dtype=np.float64), (n,))
    lo, hi = exc.p.stroke_min[:2], exc.p.stroke_max[:2]
    at_hi, at_lo = q[:, :2] >= hi - 1e-3, q[:, :2] <= lo + 1e-3
    free = np.ones((n, 2), dtype=bool)
    solving = np.ones(n, dtype=bool)  # envs still solving: their last solve drove a cylinder past a stroke end
    qd = np.zeros((n, 2))
    d2 = DLS_DAMPING**2
    for _ in range(2):
        A = J[:, :2, :2] * free[:, None, :]  # a frozen cylinder's column is zero: it takes no part
        # damped least squares: the arm stretched out along the boom is a singular pose (both move the pin
        # the same way), where a plain inverse would chatter between full-speed commands of opposite sign.
        # qd = A^T (A A^T + d^2 I)^-1 pin_rate, the symmetric 2x2 inverse in closed form
        m00 = A[:, 0, 0] * A[:, 0, 0] + A[:, 0, 1] * A[:, 0, 1] + d2
        m01 = A[:, 0, 0] * A[:, 1, 0] + A[:, 0, 1] * A[:, 1, 1]
        m11 = A[:, 1, 0] * A[:, 1, 0] + A[:, 1, 1] * A[:, 1, 1] + d2
        det = m00 * m11 - m01 * m01
        y0 = (m11 * pin_rate[:, 0] - m01 * pin_rate[:, 1]) / det
        y1 = (m00 * pin_rate[:, 1] - m01 * pin_rate[:, 0]) / det
        step = A[:, 0, :] * y0[:, None] + A[:, 1, :] * y1[:, None]
        qd = np.where(solving[:, None], step, qd)
        blocked = free & ((at_hi & (qd > 0)) | (at_lo & (qd < 0))) & solving[:, None]
        solving &= blocked.any(1)
        free &= ~blocked
        stuck = solving & ~free.any(1)  # both frozen: the pin stays
        qd[stuck] = 0.0
        solving &= ~stuck
    qd2 = (alpha_rate - J[:, 2, 0] * qd[:, 0] - J[:, 2, 1] * qd[:, 1]) / J[:, 2, 2]
    qdot = np.concatenate([qd, qd2[:, None]], 1)
    return qdot[0] if single else qdot


def track_tip(exc: Excavator, q: np.ndarray, tip_target: np.ndarray, alpha_target, speed_limits: np.ndarray,
              gain=4.0, alpha_gain=3.0, max_pin_speed=3.0, fk: dict | None = None) -> np.ndarray:
    """Normalised action in [-1, 1]^3 bringing the bucket tip to ``tip_target`` (x, z) at angle ``alpha_target``.

    Proportional control of the pin toward the pin position that puts the tip on its target at the target
    angle (saturated at ``max_pin_speed``), and of the bucket angle; each cylinder speed is clipped to its limit.

    One configuration (q (3,) -> (3,)) or n at once (q (n, 3), tip_target (n, 2), alpha_target and the gains
    scalars or (n,) -> (n, 3)); ``fk`` is ``exc.forward_kinematics_batch(q)`` if already known.
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    q = q.reshape(-1, 3)
    n = len(q)
    k = exc.forward_kinematics_batch(q) if fk is None else fk
    pin_xz, alpha = k["bucket_pin"], k["bucket_angle"]
    alpha_target = np.broadcast_to(np.asarray(alpha_target, dtype=np.float64), (n,))
    tip_target = np.broadcast_to(np.asarray(tip_target, dtype=np.float64), (n, 2))
    gain, alpha_gain, max_pin_speed = (np.broadcast_to(np.asarray(x, dtype=np.float64), (n,))
                                       for x in (gain, alpha_gain, max_pin_speed))
    r = exc.p.tip_radius
    pin_target = tip_target - r * np.stack([np.cos(alpha_target), -np.sin(alpha_target)], -1)
    v = gain[:, None] * (pin_target - pin_xz)
    speed = _norm(v)
    scale = np.divide(max_pin_speed, speed, out=np.ones(n), where=speed > max_pin_speed)
    v = v * scale[:, None]
    w = np.clip(alpha_gain * wrap_angle(alpha_target - alpha), -1.0, 1.0)
    qdot = pin_and_angle_rates_to_cylinder_speed(exc, q, v, w, jac=exc.jacobian_batch(fk=k))
    a = np.clip(qdot / speed_limits, -1.0, 1.0)
    return a[0] if single else a


def _norm(v: np.ndarray) -> np.ndarray:
    """Length of each row of (n, 2)."""
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])


def level_bucket_angle(tip_radius: float) -> float:
    """Bucket angle alpha (rad, frame B about +y) at which the mouth (strike plane) faces straight up."""
    from rockrl.sim.geometry import bucket_profile

    prof = bucket_profile(tip_radius)
    strike = np.asarray(prof.mouth_top, float) - np.asarray(prof.tip, float)  # (x_B, z_B)
    n = np.array([-strike[1], strike[0]])  # perpendicular to the strike line
    if n[1] < 0:
        n = -n  # out of the mouth: toward +z_B
    # normal in base = n_x x_B + n_z z_B with x_B = (cos a, -sin a), z_B = (sin a, cos a): zero x-component
    return float(np.arctan2(-n[0], n[1]))


def wrap_angle(a):
    """Angle difference wrapped to (-pi, pi] (a float for a scalar, elementwise for an array)."""
    w = (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi
    return float(w) if w.ndim == 0 else w


def ground_tip_angle_limits(exc: Excavator, ground_z: float, x_bins: np.ndarray, band: tuple = (-0.35, 0.10),
                            samples: tuple = (25, 25, 15)) -> tuple[np.ndarray, np.ndarray]:
    """(phi_min, phi_max) (rad, per x bin centre) of the tip angles the linkage reaches with the tip in a band
    around ground level (``ground_z + band``), from a scan of the cylinder strokes (untilted base frame).
    Bins the scan does not reach get the nearest reached bin's limits."""
    p = exc.p
    grids = [np.linspace(p.stroke_min[i], p.stroke_max[i], samples[i]) for i in range(3)]
    q = np.stack(np.meshgrid(*grids, indexing="ij"), -1).reshape(-1, 3)
    k = exc.forward_kinematics_batch(q)
    tip, pin = k["bucket_tip"], k["bucket_pin"]
    i = np.round((tip[:, 0] - x_bins[0]) / (x_bins[1] - x_bins[0])).astype(int)
    keep = k["valid"] & (band[0] <= tip[:, 1] - ground_z) & (tip[:, 1] - ground_z <= band[1]) \
        & (i >= 0) & (i < len(x_bins))
    d = tip[keep] - pin[keep]
    phi = np.arctan2(d[:, 0], -d[:, 1])
    lo = np.full(len(x_bins), np.inf)
    hi = np.full(len(x_bins), -np.inf)
    np.minimum.at(lo, i[keep], phi)
    np.maximum.at(hi, i[keep], phi)
    reached = np.isfinite(lo)
    if not reached.any():
        raise ValueError("ground_tip_angle_limits: the linkage never reaches ground level")
    idx = np.where(reached)[0]
    nearest = idx[np.abs(np.arange(len(x_bins))[:, None] - idx[None]).argmin(1)]
    return lo[nearest], hi[nearest]


class ScriptedCapturePolicy:
    """Callable on a TensorDict with ``observation`` (batched); writes ``action``. Needs the env for the
    observation ranges and the machine model; keeps one phase per env (reset it with :meth:`reset`).

    Distances (m): ``dig_depth`` of the tip below the surface while dragging; ``clearance`` of the tip above
    the soil on the approach; ``beyond`` = gap between the rock's far side and the tip where it enters the soil.
    """

    def __init__(self, env, rock_radius_guess: float = 0.5, dig_depth: float = 0.2, clearance: float = 0.25,
                 beyond: float = 0.1, drag_curl: float = 1.0, curl_at: float = 0.0, drag_speed: float = 0.5,
                 curl_lift_speed: float = 0.8):
        self.exc = Excavator(env.world.machine)
        self.lo = env.obs_lo.detach().cpu().numpy().astype(float)
        self.hi = env.obs_hi.detach().cpu().numpy().astype(float)
        self.speed_limits = np.asarray(env.world.machine.speed_limits, dtype=float)
        self.surface_z = float(env.world.surface_z)
        self.pivot_xz = np.array([float(env.world.pivot[0]), float(env.world.pivot[2])])
        self.rock_r, self.dig_depth, self.clearance, self.beyond = rock_radius_guess, dig_depth, clearance, beyond
        self.drag_curl, self.curl_at, self.drag_speed, self.curl_lift_speed = drag_curl, curl_at, drag_speed, curl_lift_speed
        self.env = env
        self.num_envs = env.num_envs
        self.phase = np.zeros(self.num_envs, dtype=int)
        self.entry_x = np.zeros(self.num_envs)  # world x where the tip entered the soil
        self.phase_steps = np.zeros(self.num_envs, dtype=int)
        self.max_press_pitch = 0.02  # rad: pressing the bucket down further only lifts the machine's front
        # carry attitude: mouth level, tilted back 0.25 rad so the rock rolls inward (frame-B angle, world)
        self.alpha_carry = level_bucket_angle(self.exc.p.tip_radius) - 0.25
        self.x_bins = np.arange(-14.0, -5.99, 0.25)
        self.phi_min, self.phi_max = ground_tip_angle_limits(self.exc, self.surface_z, self.x_bins)
        self.device = env.device

    # ---------------------------------------------------------------- frames
    def to_world(self, p_base: np.ndarray, pitch) -> np.ndarray:
        """Base-frame (x, z) -> world (x, z): rotation by the pitch about +y through the tilt pivot. One point
        (2,) with a scalar pitch, or n points (n, 2) with pitches (n,)."""
        c, s = np.cos(pitch), np.sin(pitch)
        d = np.asarray(p_base, float) - self.pivot_xz
        return self.pivot_xz + np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

    def to_base(self, p_world: np.ndarray, pitch) -> np.ndarray:
        return self.to_world(p_world, -pitch)

    def dig_phi(self, tip_x):
        """Tip angle (rad, world) for dragging at tip x (a float, or elementwise for an array): 5 deg inside
        what the linkage holds there, within [-15, 20] deg of vertical (attack angle of the cutting plate
        35-55 deg)."""
        lo = np.interp(tip_x, self.x_bins, self.phi_min) + np.radians(5.0)
        hi = np.interp(tip_x, self.x_bins, self.phi_max) - np.radians(5.0)
        phi = np.clip(np.clip(0.0, lo, hi), np.radians(-15.0), np.radians(20.0))
        return float(phi) if np.ndim(phi) == 0 else phi

    def reset(self, mask=None):
        if mask is None:
            self.phase[:] = APPROACH
        else:
            self.phase[np.asarray(mask, dtype=bool).reshape(-1)] = APPROACH

    def denormalise(self, obs: np.ndarray) -> np.ndarray:
        obs = obs[..., :len(self.lo)]  # the paper's 17 entries (task.observation=relative appends 4)
        return self.lo + (obs + 1.0) * 0.5 * (self.hi - self.lo)

    def _track(self, q, tip_w, alpha_w, pitch, **kw) -> np.ndarray:
        """Action bringing the tip to world ``tip_w`` at world frame-B angle ``alpha_w`` (per env: (n, ...))."""
        return track_tip(self.exc, q, self.to_base(tip_w, pitch), alpha_w - pitch, self.speed_limits, **kw)

    def pose(self, raw: np.ndarray) -> dict:
        """What the phases read from denormalised observations raw (n, 17): q, pitch, the forward kinematics
        ``fk``, and in the world frame the bucket tip, its frame-B angle alpha, the rock, goal and bucket centre."""
        q, pitch = raw[:, 0:3], raw[:, 15]
        k = self.exc.forward_kinematics_batch(q)
        return {"q": q, "pitch": pitch, "fk": k, "tip": self.to_world(k["bucket_tip"], pitch),
                "alpha": k["bucket_angle"] + pitch,  # world frame-B angle
                "rock": self.to_world(raw[:, 11:13], pitch), "goal": self.to_world(raw[:, 13:15], pitch),
                "centre": self.to_world(raw[:, 9:11], pitch)}

    def read_phase(self, pose: dict) -> None:
        """Hook before the phases' commands: the phase machine keeps its own state (MemorylessCapturePolicy
        replaces it from the pose)."""

    def act_numpy(self, obs: np.ndarray) -> np.ndarray:
        """Actions (n, 3) for observations (n, 17 or more: the paper's entries come first), all envs at once: each
        env's phase picks its tracking command (tip target, bucket angle, gains) and its transition test; an env
        changes phase at most once per call, and runs the new phase's command from the next call on."""
        obs = np.asarray(obs, dtype=float)
        raw = self.denormalise(obs.reshape(-1, obs.shape[-1]))
        n = raw.shape[0]
        s, r = self.surface_z, self.rock_r
        g = self.pose(raw)
        q, pitch, k, tip, alpha = g["q"], g["pitch"], g["fk"], g["tip"], g["alpha"]
        rock, goal, centre = g["rock"], g["goal"], g["centre"]
        self.read_phase(g)
        ph = self.phase.copy()
        approach, descend, drag, curl = ph == APPROACH, ph == DESCEND, ph == DRAG, ph == CURL
        carry = ~(approach | descend | drag | curl)
        # the tracking command of each env's phase (every phase's formula is evaluated for all envs, each env
        # takes its own phase's row)
        target = np.zeros((n, 2))
        alpha_w = np.zeros(n)
        gain, alpha_gain, max_pin = np.full(n, 4.0), np.full(n, 3.0), np.full(n, 3.0)

        # APPROACH: tip above the soil just beyond the rock's far side, pointing down
        x_in = rock[:, 0] - r - self.beyond
        t = np.stack([x_in, np.full(n, s + self.clearance)], -1)
        a_t = np.pi / 2 - self.dig_phi(x_in)
        target[approach], alpha_w[approach], max_pin[approach] = t[approach], a_t[approach], 2.0
        self.phase_steps[approach] = 0
        to_descend = approach & (_norm(tip - t) < 0.2) & (np.abs(wrap_angle(alpha - a_t)) < 0.2)

        # DESCEND: straight down to the digging depth at the entry point
        t = np.stack([self.entry_x, np.full(n, s - self.dig_depth)], -1)
        a_t = np.pi / 2 - self.dig_phi(self.entry_x)
        target[descend], alpha_w[descend], max_pin[descend] = t[descend], a_t[descend], 0.6
        self.phase_steps[descend] += 1
        # the soil may refuse a vertical push: drag from where the tip is once it stalls (lifting the front of
        # the machine instead of going down) or after 0.75 s
        to_drag = descend & ((tip[:, 1] < s - self.dig_depth + 0.06) | (pitch > self.max_press_pitch)
                             | (self.phase_steps > 45))

        # DRAG: a carrot ahead of the tip at the digging depth, raised while the machine's front lifts (the
        # bucket presses harder than the soil yields)
        lift = 5.0 * np.maximum(pitch - self.max_press_pitch, 0.0)
        t = np.stack([tip[:, 0] + 0.8, s - self.dig_depth + lift], -1)
        # curl progressively while the tip passes under the rock: the edge sweeps up behind it
        progress = np.clip((tip[:, 0] - self.entry_x) / np.maximum(rock[:, 0] + self.curl_at - self.entry_x, 0.1),
                           0, 1)
        alpha_dig = np.pi / 2 - self.dig_phi(tip[:, 0] + 0.3)
        a_t = alpha_dig + self.drag_curl * progress * wrap_angle(self.alpha_carry - alpha_dig)
        target[drag], alpha_w[drag], max_pin[drag] = t[drag], a_t[drag], self.drag_speed
        to_curl = drag & ((tip[:, 0] > rock[:, 0] + self.curl_at) | (_norm(rock - centre) < 0.5))

        # CURL: curl while already heading for the goal, slowly (the rock must roll in before it is lifted far)
        t = goal + (tip - centre)
        target[curl], alpha_w[curl], alpha_gain[curl] = t[curl], self.alpha_carry, 6.0
        max_pin[curl] = self.curl_lift_speed
        to_carry = curl & (np.abs(wrap_angle(alpha - self.alpha_carry)) < 0.25)

        # CARRY: tip target that puts the rock (which sits near the cavity centre) on the goal
        offset = np.where((_norm(rock - centre) > 1.5)[:, None], tip - centre, tip - rock)
        t = goal + offset
        target[carry], alpha_w[carry], gain[carry], max_pin[carry] = t[carry], self.alpha_carry, 2.0, 1.5

        self.entry_x[to_descend] = x_in[to_descend]
        self.phase[to_descend], self.phase[to_drag], self.phase[to_curl] = DESCEND, DRAG, CURL
        self.phase[to_carry] = CARRY
        a = self._track(q, target, alpha_w, pitch, gain=gain, alpha_gain=alpha_gain, max_pin_speed=max_pin, fk=k)
        return np.clip(a, -1.0, 1.0)

    def __call__(self, td):
        obs = td.get("observation").detach().cpu().numpy()
        # a new episode starts where the env's step counter is 0 (after a full or masked reset)
        self.reset((self.env.step_count == 0).detach().cpu().numpy())
        td.set("action", torch.as_tensor(self.act_numpy(obs), dtype=torch.float32, device=td.device))
        return td


class EarlyCurlCapturePolicy(ScriptedCapturePolicy):
    """The scripted controller with ``curl_at=-0.25``: DRAG turns to CURL once the tip is within 0.25 m of the
    rock's x instead of past it. In sand the drag pushes the rock 0.6-0.9 m ahead of the cutting edge, so the tip
    reaches the rock's centre late and rocks far from the machine run out of time in the carry
    (dev/sand_failures.py). Select it with
    ``baseline_policy=rockrl.task.scripted:EarlyCurlCapturePolicy``."""

    def __init__(self, env, **kw):
        kw.setdefault("curl_at", -0.25)
        super().__init__(env, **kw)


class MemorylessCapturePolicy(EarlyCurlCapturePolicy):
    """The early-curl controller with its phase read from the current observation alone, at every call.

    ScriptedCapturePolicy's phase machine remembers where the dig began (``entry_x``), how long it has pressed down
    and which phases it has passed. Labelling a *trained* policy's states with it (DAgger, ``ppo.guidance``) then
    gives labels that depend on the controller's own history in shadow: the policy digs, say, without the approach
    pose the controller waits for, and the controller keeps asking for that pose. This variant is a function of
    o_t, the same as the network it teaches. Each call picks the phase from the bucket tip, the rock and the bucket
    angle (world frame; ``s`` = soil surface height, ``d`` = |rock CoM - bucket centre|):

    - CURL if the rock is in the cavity (d < ``hold_dist``), or the tip is past ``curl_at`` of the rock's x
      and the rock within ``near_dist``; then CARRY once the bucket is within 0.25 rad of the carry attitude;
    - else DRAG if the tip is ``drag_depth`` below the surface, up to ``max_drag_reach`` behind the rock (the
      stateful controller's 0.75 s press ends the descent about there, -0.06 to -0.09 m: scripts in RESULTS.md),
      or it touches the surface while the machine's front lifts;
    - else DESCEND if the tip is within ``entry_tol`` of the entry point beyond the rock, below the approach
      height plus 0.2 m and pointing down (within 0.3 rad);
    - else APPROACH.

    The dig's entry point is the current rock's far side (the stateful controller keeps the first one). Each phase's
    command is ScriptedCapturePolicy's. Thresholds (m) come from the phase statistics of early-curl episodes at the
    default fidelity: in the drag the tip lay 0.26-0.76 m behind the rock with d 0.57-1.0, in the curl d < 0.73.
    """

    def __init__(self, env, hold_dist: float = 0.5, near_dist: float = 1.0, drag_depth: float = 0.06,
                 max_drag_reach: float = 2.0, entry_tol: float = 0.3, **kw):
        super().__init__(env, **kw)
        self.hold_dist, self.near_dist, self.drag_depth = hold_dist, near_dist, drag_depth
        self.max_drag_reach, self.entry_tol = max_drag_reach, entry_tol

    def infer_phase(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(phase (n,), entry x (n,), world m) of denormalised observations raw (n, 17)."""
        return self.phase_of(self.pose(raw))

    def phase_of(self, pose: dict) -> tuple[np.ndarray, np.ndarray]:
        """(phase (n,), entry x (n,), world m) of a :meth:`pose`."""
        tip, alpha, rock, pitch = pose["tip"], pose["alpha"], pose["rock"], pose["pitch"]
        s, n = self.surface_z, len(tip)
        d = _norm(rock - pose["centre"])
        behind = tip[:, 0] - rock[:, 0]  # < 0: the tip is on the rock's far side
        x_in = rock[:, 0] - self.rock_r - self.beyond
        curling = (d < self.hold_dist) | ((behind > self.curl_at) & (d < self.near_dist))
        carrying = curling & (np.abs(wrap_angle(alpha - self.alpha_carry)) < 0.25)
        in_soil = (tip[:, 1] < s - self.drag_depth) | ((tip[:, 1] < s) & (pitch > self.max_press_pitch))
        dragging = ~curling & in_soil & (behind <= self.curl_at) & (behind > -self.max_drag_reach)
        a_down = np.pi / 2 - self.dig_phi(x_in)
        descending = (~curling & ~dragging & (np.abs(tip[:, 0] - x_in) < self.entry_tol)
                      & (tip[:, 1] < s + self.clearance + 0.2) & (np.abs(wrap_angle(alpha - a_down)) < 0.3))
        phase = np.full(n, APPROACH)
        phase[descending], phase[dragging], phase[curling], phase[carrying] = DESCEND, DRAG, CURL, CARRY
        return phase, x_in

    def read_phase(self, pose: dict) -> None:
        """The phase, entry point and press counter from this call's pose alone, for any n (the state arrays are
        rebuilt at each call)."""
        self.phase, self.entry_x = self.phase_of(pose)
        self.phase_steps = np.zeros(len(self.phase), dtype=int)  # no press timeout: DRAG starts from the tip's depth
