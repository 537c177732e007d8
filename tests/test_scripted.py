"""The scripted controller's batched form (rockrl.task.scripted: all envs at once) against the per-env loop it
replaced, and the batched linkage kinematics against the scalar numpy reference."""

import numpy as np
import pytest
import torch

from rockrl.config import compose
from rockrl.task.scripted import APPROACH, CARRY, CURL, DESCEND, DLS_DAMPING, DRAG, ScriptedCapturePolicy, track_tip
from rockrl.sim.excavator import Excavator, ExcavatorParams


# ------------------------------------------------------------------------------------------------------
# reference: the per-env loop of rockrl.task.scripted before it was batched (copied verbatim, scalar helpers
# included), driven by the policy's own parameters and kept state of its own
# ------------------------------------------------------------------------------------------------------


def _ref_wrap_angle(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _ref_pin_and_angle_rates_to_cylinder_speed(exc, q, pin_rate, alpha_rate):
    J = exc.jacobian(q)
    lo, hi = exc.p.stroke_min, exc.p.stroke_max
    free = np.ones(2, dtype=bool)
    qdot = np.zeros(3)
    for _ in range(2):
        qdot[:2] = 0.0
        A = J[:2, :2][:, free]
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


def _ref_track_tip(exc, q, tip_target, alpha_target, speed_limits, gain=4.0, alpha_gain=3.0, max_pin_speed=3.0):
    pin, alpha = exc.bucket_pose(q)
    pin_xz = np.array([pin[0], pin[2]])
    r = exc.p.tip_radius
    pin_target = np.asarray(tip_target, dtype=float) - r * np.array([np.cos(alpha_target), -np.sin(alpha_target)])
    v = gain * (pin_target - pin_xz)
    speed = np.linalg.norm(v)
    if speed > max_pin_speed:
        v *= max_pin_speed / speed
    w = float(np.clip(alpha_gain * _ref_wrap_angle(alpha_target - alpha), -1.0, 1.0))
    qdot = _ref_pin_and_angle_rates_to_cylinder_speed(exc, q, v, w)
    return np.clip(qdot / speed_limits, -1.0, 1.0)


class _ReferenceLoop:
    def __init__(self, pol: ScriptedCapturePolicy):
        self.p = pol
        self.phase = np.zeros(pol.num_envs, dtype=int)
        self.entry_x = np.zeros(pol.num_envs)
        self.phase_steps = np.zeros(pol.num_envs, dtype=int)

    def reset(self, mask):
        self.phase[np.asarray(mask, dtype=bool).reshape(-1)] = APPROACH

    def to_world(self, p_base, pitch):
        c, s = np.cos(pitch), np.sin(pitch)
        d = np.asarray(p_base, float) - self.p.pivot_xz
        return self.p.pivot_xz + np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    def dig_phi(self, tip_x):
        p = self.p
        lo = float(np.interp(tip_x, p.x_bins, p.phi_min)) + np.radians(5.0)
        hi = float(np.interp(tip_x, p.x_bins, p.phi_max)) - np.radians(5.0)
        return float(np.clip(np.clip(0.0, lo, hi), np.radians(-15.0), np.radians(20.0)))

    def _track(self, q, tip_w, alpha_w, pitch, **kw):
        return _ref_track_tip(self.p.exc, q, self.to_world(tip_w, -pitch), alpha_w - pitch, self.p.speed_limits, **kw)

    def act_numpy(self, obs):
        P = self.p
        raw = P.denormalise(np.asarray(obs, dtype=float).reshape(-1, 17))
        out = np.zeros((raw.shape[0], 3))
        s, r = P.surface_z, P.rock_r
        for e, o in enumerate(raw):
            q, pitch = o[0:3], float(o[15])
            k = P.exc.forward_kinematics(q)
            tip = self.to_world(k["bucket_tip"], pitch)
            alpha = k["bucket_angle"] + pitch
            rock, goal = self.to_world(o[11:13], pitch), self.to_world(o[13:15], pitch)
            centre = self.to_world(o[9:11], pitch)
            ph = self.phase[e]
            if ph == APPROACH:
                self.phase_steps[e] = 0
                x_in = rock[0] - r - P.beyond
                target = np.array([x_in, s + P.clearance])
                phi = self.dig_phi(x_in)
                a = self._track(q, target, np.pi / 2 - phi, pitch, max_pin_speed=2.0)
                if np.linalg.norm(tip - target) < 0.2 and abs(_ref_wrap_angle(alpha - (np.pi / 2 - phi))) < 0.2:
                    ph, self.entry_x[e] = DESCEND, x_in
            elif ph == DESCEND:
                target = np.array([self.entry_x[e], s - P.dig_depth])
                a = self._track(q, target, np.pi / 2 - self.dig_phi(self.entry_x[e]), pitch, max_pin_speed=0.6)
                self.phase_steps[e] += 1
                if tip[1] < s - P.dig_depth + 0.06 or pitch > P.max_press_pitch or self.phase_steps[e] > 45:
                    ph = DRAG
            elif ph == DRAG:
                lift = 5.0 * max(pitch - P.max_press_pitch, 0.0)
                target = np.array([tip[0] + 0.8, s - P.dig_depth + lift])
                progress = np.clip((tip[0] - self.entry_x[e]) / max(rock[0] + P.curl_at - self.entry_x[e], 0.1), 0, 1)
                alpha_dig = np.pi / 2 - self.dig_phi(tip[0] + 0.3)
                alpha_t = alpha_dig + P.drag_curl * progress * _ref_wrap_angle(P.alpha_carry - alpha_dig)
                a = self._track(q, target, alpha_t, pitch, max_pin_speed=P.drag_speed)
                if tip[0] > rock[0] + P.curl_at or np.linalg.norm(rock - centre) < 0.5:
                    ph = CURL
            elif ph == CURL:
                target = goal + (tip - centre)
                a = self._track(q, target, P.alpha_carry, pitch, max_pin_speed=P.curl_lift_speed, alpha_gain=6.0)
                if abs(_ref_wrap_angle(alpha - P.alpha_carry)) < 0.25:
                    ph = CARRY
            else:
                offset = tip - centre if np.linalg.norm(rock - centre) > 1.5 else tip - rock
                a = self._track(q, goal + offset, P.alpha_carry, pitch, gain=2.0, max_pin_speed=1.5)
            self.phase[e] = ph
            out[e] = a
        return np.clip(out, -1.0, 1.0)


# ------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def machine():
    return Excavator(ExcavatorParams.from_cfg(compose(["sim=ci", "device=cpu"]).machine))


def test_batched_kinematics_match_the_warp_linkage(machine):
    """The numpy kinematics (batched; forward_kinematics / jacobian are its one-row case) against the Warp
    functions the simulator runs (an independent float32 implementation)."""
    from rockrl.sim import excavator as exc

    p = machine.p
    q = np.random.default_rng(0).uniform(p.stroke_min, p.stroke_max, (500, 3))
    q[:20] = np.where(np.random.default_rng(1).random((20, 3)) < 0.5, p.stroke_min, p.stroke_max)  # corners
    q = q.astype(np.float32).astype(np.float64)  # the inputs Warp sees
    fk, J = machine.forward_kinematics_batch(q), machine.jacobian_batch(q)
    out = exc.evaluate_warp(p.to_warp(), q)
    pin = out["pose"][:, [0, 2]]
    angle = 2.0 * np.arctan2(out["pose"][:, 4], out["pose"][:, 6])  # frame B = R_y(alpha): quat (0, sin, 0, cos)
    np.testing.assert_allclose(out["pose"][:, [3, 5]], 0.0, atol=1e-6)
    np.testing.assert_allclose(fk["bucket_pin"], pin, rtol=0, atol=5e-5)
    np.testing.assert_allclose(np.cos(fk["bucket_angle"] - angle), 1.0, rtol=0, atol=1e-8)
    np.testing.assert_allclose(J, out["jacobian"], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(fk["valid"], out["valid"] > 0.5)
    np.testing.assert_array_equal(machine.jacobian_batch(fk=fk), J)
    # the one-configuration forms are rows of the batch
    k = machine.forward_kinematics(q[7])
    assert isinstance(k["bucket_angle"], float) and isinstance(k["valid"], bool)
    np.testing.assert_array_equal(k["bucket_tip"], fk["bucket_tip"][7])
    np.testing.assert_array_equal(machine.jacobian(q[7]), J[7])


def test_batched_tip_tracking_matches_the_scalar_reference(machine):
    """Random poses, targets and gains, with cylinders parked at their stroke ends (the frozen-joint passes)."""
    p = machine.p
    rng = np.random.default_rng(2)
    n = 400
    q = rng.uniform(p.stroke_min, p.stroke_max, (n, 3))
    ends = rng.random((n, 2))
    q[:, :2] = np.where(ends < 0.25, p.stroke_min[:2], np.where(ends > 0.75, p.stroke_max[:2], q[:, :2]))
    tip = machine.forward_kinematics_batch(q)["bucket_tip"] + rng.normal(0, 1.5, (n, 2))
    alpha_t = rng.uniform(-np.pi, np.pi, n)
    gain, alpha_gain, max_pin = rng.uniform(1, 5, n), rng.uniform(1, 7, n), rng.uniform(0.3, 3, n)
    a = track_tip(machine, q, tip, alpha_t, p.speed_limits, gain=gain, alpha_gain=alpha_gain, max_pin_speed=max_pin)
    ref = np.stack([_ref_track_tip(machine, q[i], tip[i], alpha_t[i], p.speed_limits, gain=gain[i],
                                   alpha_gain=alpha_gain[i], max_pin_speed=max_pin[i]) for i in range(n)])
    np.testing.assert_allclose(a, ref, rtol=0, atol=1e-9)
    assert (np.abs(a) == 1).any() and ((q[:, :2] == p.stroke_min[:2]) | (q[:, :2] == p.stroke_max[:2])).any()
    np.testing.assert_array_equal(track_tip(machine, q[7], tip[7], alpha_t[7], p.speed_limits, gain=gain[7],
                                            alpha_gain=alpha_gain[7], max_pin_speed=max_pin[7]), a[7])


def test_controller_captures_rocks_and_matches_the_per_env_loop_on_its_rollout():
    """The hand-written baseline reaches C_goal at the end of some episodes: the env is solvable by a simple strategy
    (sim=ci, 4 envs, seed 0, one episode each through rockrl.evaluate.run_episodes; 3/4 when written; default
    fidelity: see the notes). The observations of its first 300 steps (every episode ran to the 500-step horizon when
    written), replayed through the batched act_numpy and the old per-env loop with envs 0 and 2 restarted at step
    250, give the same phase at every step and the same actions to 1e-9."""
    from rockrl.evaluate import run_episodes
    from rockrl.task.env import make_env

    cfg = compose(["sim=ci"])
    env = make_env(cfg, num_envs=4, device="cpu")
    env.set_seed(0)
    pol = ScriptedCapturePolicy(env)
    record = []

    class Recorder:  # the policy that run_episodes drives, recording each observation and which envs just started
        def __call__(self, td):
            starts = (env.step_count == 0).cpu().numpy().reshape(-1).copy()
            record.append((td.get("observation").cpu().numpy().copy(), starts))
            return pol(td)

        def reset(self, mask):
            pol.reset(mask)

    rows, _ = run_episodes(env, Recorder(), 4, cfg.task, env.world.control_dt, record_envs=0)
    assert len(rows) == 4
    assert sum(r["success"] for r in rows) >= 1, rows

    new, ref = ScriptedCapturePolicy(env), _ReferenceLoop(pol)
    phases = []
    for t, (obs, starts) in enumerate(record[:300]):
        if t == 250:
            starts = starts | np.array([True, False, True, False])  # two envs restart, two carry on
        new.reset(starts)
        ref.reset(starts)
        a_new, a_ref = new.act_numpy(obs), ref.act_numpy(obs)
        np.testing.assert_array_equal(new.phase, ref.phase)
        np.testing.assert_array_equal(new.phase_steps, ref.phase_steps)
        np.testing.assert_allclose(new.entry_x, ref.entry_x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a_new, a_ref, rtol=0, atol=1e-9)
        phases.append(new.phase.copy())
    phases = np.array(phases)
    # the replay went through every phase (so every branch and transition was compared)
    assert set(np.unique(phases)) == {APPROACH, DESCEND, DRAG, CURL, CARRY}, np.unique(phases)


def _stub_env(params, surface_z=-1.30):
    """What ScriptedCapturePolicy reads from an env (machine model, observation bounds, soil surface, tilt
    pivot), without a simulation."""
    from types import SimpleNamespace

    from rockrl.task.env import observation_bounds

    lo, hi = observation_bounds(params)
    world = SimpleNamespace(machine=params, surface_z=surface_z, pivot=(0.0, 0.0, surface_z))
    return SimpleNamespace(world=world, obs_lo=torch.tensor(lo, dtype=torch.float32),
                           obs_hi=torch.tensor(hi, dtype=torch.float32), num_envs=1, device="cpu")


def test_negative_curl_at_starts_the_curl_before_the_tip_passes_a_pushed_rock(machine):
    """Sand pushes the rock ahead of the cutting edge during the drag (dev/sand_failures.py), so the tip
    reaches the rock's centre late. curl_at < 0 (rockrl.task.scripted.EarlyCurlCapturePolicy: -0.25 m) switches DRAG
    to CURL once the tip is within |curl_at| of the rock's x; the default (0) keeps dragging."""
    from rockrl.task.env import observation_bounds
    from rockrl.task.scripted import EarlyCurlCapturePolicy

    p = machine.p
    env = _stub_env(p)
    lo, hi = observation_bounds(p)
    q = 0.5 * (p.stroke_min + p.stroke_max)
    tip = machine.forward_kinematics_batch(q[None])["bucket_tip"][0]  # base = world at zero pitch
    raw = np.zeros(17)
    raw[0:3] = q
    raw[9:11] = tip + np.array([-1.0, 1.0])  # bucket centre: > 0.5 m from the rock (that trigger stays off)
    raw[11:13] = tip + np.array([0.2, 0.5])  # rock 0.2 m ahead of the tip (toward the machine), above it
    raw[13:15] = (-7.0, 1.5)  # goal
    obs = np.clip(2.0 * (raw - lo) / (hi - lo) - 1.0, -1.0, 1.0)[None]
    phases = {}
    for name, pol in (("default", ScriptedCapturePolicy(env)), ("early", EarlyCurlCapturePolicy(env))):
        pol.phase[:] = DRAG
        pol.entry_x[:] = tip[0] - 0.6
        pol.act_numpy(obs)
        phases[name] = int(pol.phase[0])
    assert EarlyCurlCapturePolicy(env).curl_at == -0.25
    assert phases == {"default": DRAG, "early": CURL}, phases


def _record_early_curl(steps=300):
    """(env, [(observation, episode starts)] of the early-curl controller on sim=ci, 4 envs, 250-step episodes,
    [the phase each step acted in])."""
    from rockrl.task.env import make_env
    from rockrl.task.scripted import EarlyCurlCapturePolicy

    env = make_env(compose(["sim=ci", "device=cpu", "task.horizon=250"]), num_envs=4, device="cpu")
    env.set_seed(0)
    pol = EarlyCurlCapturePolicy(env)
    record, acting = [], []

    def recorder(td):
        starts = (env.step_count == 0).cpu().numpy().reshape(-1).copy()
        record.append(td.get("observation").cpu().numpy().copy())
        pol.reset(starts)
        acting.append(pol.phase.copy())  # act_numpy runs this phase's command, then switches for the next call
        return pol(td)

    with torch.no_grad():
        env.rollout(steps, recorder, break_when_any_done=False)
    return env, record, np.array(acting)


def test_memoryless_controller_is_a_function_of_the_observation_and_follows_the_phase_machine():
    """MemorylessCapturePolicy (the DAgger / ppo.guidance teacher) reads its phase from o_t alone: the observations
    of early-curl episodes give the same actions, to the bit, replayed in order or shuffled through a fresh
    instance. And its phase is the stateful controller's at most steps of those episodes, with all five phases met
    (0.90 of the steps here, 0.97 at the default fidelity: they differ around a switch, mostly where the memoryless
    one starts descending a few steps earlier, RESULTS.md)."""
    from rockrl.task.scripted import MemorylessCapturePolicy

    env, record, acting = _record_early_curl()
    obs = np.concatenate(record)  # (steps * 4, 17)
    in_order = MemorylessCapturePolicy(env)
    a_in_order = np.stack([in_order.act_numpy(o) for o in record]).reshape(-1, 3)
    perm = np.random.default_rng(0).permutation(len(obs))
    shuffled = MemorylessCapturePolicy(env)
    a_shuffled = np.empty_like(a_in_order)
    for chunk in np.array_split(perm, 75):  # 75 calls of 16 observations each, from any envs and steps
        a_shuffled[chunk] = shuffled.act_numpy(obs[chunk])
    np.testing.assert_array_equal(a_shuffled, a_in_order)

    phase, _ = in_order.infer_phase(in_order.denormalise(obs))
    agree = (phase == acting.reshape(-1)).mean()
    assert set(np.unique(phase)) == {APPROACH, DESCEND, DRAG, CURL, CARRY}, np.unique(phase)
    assert agree > 0.85, agree


def test_memoryless_controller_captures_and_carries_rocks():
    """Driving (not only labelling), the memoryless controller solves episodes as the stateful one does (sim=ci,
    4 envs, seed 0; both 4/4 when written; at the default fidelity 8/8 in training conditions and 7/8 in sand,
    CPU, RESULTS.md)."""
    from rockrl.task.env import make_env
    from rockrl.evaluate import run_episodes
    from rockrl.task.scripted import MemorylessCapturePolicy

    cfg = compose(["sim=ci"])
    env = make_env(cfg, num_envs=4, device="cpu")
    env.set_seed(0)
    rows, _ = run_episodes(env, MemorylessCapturePolicy(env), 4, cfg.task, env.world.control_dt, record_envs=0)
    assert sum(r["success"] for r in rows) >= 3, rows
