"""Beyond the paper: failure penalty, goal-tolerance curriculum, safety metrics (CPU, sim=ci, 2 envs)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rockrl import train as T
from rockrl.config import compose
from rockrl.task.env import make_env
from rockrl.util.errors import ConfigError
from rockrl.evaluate import format_table, summarise
from rockrl.task.reward import CurriculumSchedule, RewardParams, failure_term
from rockrl.task.safety import bucket_speed_near_cabin, cylinder_power_kW, relief_force_ratio, rock_thrown_speed

try:
    from test_train_pipeline import SMALL, PointMassCaptureEnv
except ImportError:
    from tests.test_train_pipeline import SMALL, PointMassCaptureEnv

ACTION = torch.tensor([[0.8, -0.6, 0.5], [-0.5, 0.7, -0.9]])


# ---- pure functions, hand-checked -------------------------------------------------------------


def test_cylinder_power_is_gross_mechanical_power():
    f = torch.tensor([[1000.0, -200.0, 50.0]])  # kN
    v = torch.tensor([[0.1, 0.3, -0.2]])  # m/s
    # |1000*0.1| + |-200*0.3| + |50*-0.2| = 100 + 60 + 10 kW (negative work counts as used)
    assert cylinder_power_kW(f, v).item() == pytest.approx(170.0)


def test_relief_force_ratio_uses_push_or_pull_capacity():
    push, pull = torch.tensor([2000.0, 1000.0, 800.0]), torch.tensor([1000.0, 500.0, 400.0])
    f = torch.tensor([[1000.0, 100.0, 0.0], [-900.0, 0.0, -440.0]])
    # env 0: 1000/2000 = 0.5 (boom pushes); env 1: 900/1000 = 0.9 vs 440/400 = 1.1 (bucket pulls past relief)
    np.testing.assert_allclose(relief_force_ratio(f, push, pull).numpy(), [0.5, 1.1], rtol=1e-6)


def test_bucket_speed_counts_only_inside_the_cabin_radius():
    prev = torch.tensor([[-3.0, 0.0, 1.0], [-6.0, 0.0, 1.0]])
    now = prev + torch.tensor([[0.03, 0.0, 0.04], [0.03, 0.0, 0.04]])  # 0.05 m in 1/60 s = 3 m/s
    speed = bucket_speed_near_cabin(now, prev, 1.0 / 60.0, radius=4.0)
    # env 0 at |(-2.97, 0, 1.04)| = 3.15 m < 4 m: 3 m/s; env 1 at 5.9 m: outside, 0
    np.testing.assert_allclose(speed.numpy(), [3.0, 0.0], rtol=1e-5)


def test_failure_term_and_curriculum_schedule():
    assert failure_term(torch.tensor([True, False]), 2.5).tolist() == [-2.5, 0.0]
    s = CurriculumSchedule(start_delta_prox=0.6, end_delta_prox=0.2, steps=1000)
    assert [s(0), s(500), s(1000), s(10**6)] == pytest.approx([0.6, 0.4, 0.2, 0.2])
    assert CurriculumSchedule.from_cfg(compose(["sim=ci"]).task) is None  # off by default (the paper)
    on = CurriculumSchedule.from_cfg(compose(["sim=ci", "task.curriculum.enabled=true", "task.curriculum.steps=100"]).task)
    assert (on.start_delta_prox, on.end_delta_prox, on.steps) == (0.6, 0.2, 100)
    # a training tolerance tighter than the judged one: constant without the curriculum, its end with it
    fixed = CurriculumSchedule.from_cfg(compose(["sim=ci", "task.train_delta_prox=0.15"]).task)
    assert [fixed(0), fixed(10**6)] == pytest.approx([0.15, 0.15])
    both = CurriculumSchedule.from_cfg(compose(["sim=ci", "task.train_delta_prox=0.15", "task.curriculum.enabled=true",
                                                "task.curriculum.steps=100"]).task)
    assert [both(0), both(50), both(100)] == pytest.approx([0.6, 0.375, 0.15])


@pytest.mark.parametrize("override,key", [
    ("task.failure_penalty=-1", "task.failure_penalty"), ("task.cabin_radius=0", "task.cabin_radius"),
    ("task.curriculum.start_delta_prox=0.1", "task.curriculum.start_delta_prox"),
    ("task.curriculum.steps=0", "task.curriculum.steps"), ("task.train_delta_prox=0.3", "task.train_delta_prox"),
    ("task.train_delta_prox=0", "task.train_delta_prox")])
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ConfigError, match=rf"^{key}:"):
        compose(["sim=ci", override])


def test_paper_defaults_are_off():
    t = compose(["sim=ci"]).task
    assert t.failure_penalty == 0.0 and not t.curriculum.enabled
    assert RewardParams.from_cfg(t).failure_penalty == 0.0



def test_rock_thrown_speed_needs_speed_both_absolute_and_against_the_bucket():
    pin = torch.zeros(4, 3)
    rock = torch.tensor([[1.0, 0.0, 0.0]] * 4)  # 1 m from the pin along x
    omega = torch.tensor([[0.0, 0.0, 2.0]] * 4)  # 2 rad/s about z: the bucket's field at the rock is (0, 2, 0)
    pin_vel = torch.tensor([[3.0, 0.0, 0.0]] * 4)  # plus 3 m/s along x: (3, 2, 0), |.| = 3.61 m/s
    vel = torch.tensor([[3.0, 2.0, 0.0],    # carried: moves with the bucket, 3.61 m/s absolute, 0 relative
                        [0.0, 0.0, 0.0],    # at rest while the bucket sweeps past: 0 absolute, 3.61 relative
                        [3.0, 2.0, -5.0],   # falling out at 5 m/s against the bucket: 6.16 absolute, 5 relative
                        [6.0, 6.0, 0.0]])   # flung ahead: 8.49 absolute, |(3, 4, 0)| = 5 relative
    np.testing.assert_allclose(rock_thrown_speed(rock, vel, pin, pin_vel, omega).numpy(), [0.0, 0.0, 5.0, 5.0],
                               atol=1e-6)


def _bucket_point(xform: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """World position of a point at ``local`` in the bucket frame: xform [N, 7] = (p, q xyzw), Warp's layout."""
    p, q = xform[:, :3], xform[:, 3:]
    u, w = q[:, :3], q[:, 3:]
    t = 2.0 * torch.linalg.cross(u, local.expand_as(u), dim=-1)
    return p + local + w * t + torch.linalg.cross(u, t, dim=-1)


def test_a_rock_carried_with_the_bucket_has_no_thrown_speed_in_the_env():
    """The world's bucket pin velocity and angular velocity describe the bucket's rigid motion: a point fixed in the
    bucket frame moves, over one control step, at the velocity the thrown speed subtracts (so a rock carried in the
    bucket is not thrown, however fast the bucket goes)."""
    env = _env(["task.horizon=20"])
    td = env.reset()
    for _ in range(6):  # the cylinders moving at steady commanded speeds
        td = env.step_mdp(env.step(td.set("action", ACTION)))
    local = torch.tensor([0.5, 0.0, 0.3])  # a point 0.58 m from the pin, fixed in the bucket
    before = _bucket_point(env.views["bucket_xform"].clone(), local)
    td = env.step(td.set("action", ACTION))
    v = env.views
    after = _bucket_point(v["bucket_xform"], local)
    moved = (after - before) / env.world.control_dt  # m/s over the control step
    carried = v["bucket_lin_vel"] + torch.linalg.cross(v["bucket_ang_vel"], after - v["bucket_xform"][:, :3], dim=-1)
    assert (moved.norm(dim=-1) > 0.05).all()  # the bucket moves
    torch.testing.assert_close(carried, moved, atol=0.02 * float(moved.norm(dim=-1).max()), rtol=0.0)
    assert (rock_thrown_speed(after, moved, v["bucket_xform"][:, :3], v["bucket_lin_vel"], v["bucket_ang_vel"])
            < 0.03 * moved.norm(dim=-1)).all()
    # the raw key the episode statistic reads is this function of the world's state
    expect = rock_thrown_speed(v["rock_pos"], v["rock_vel"], v["bucket_xform"][:, :3], v["bucket_lin_vel"],
                               v["bucket_ang_vel"])
    torch.testing.assert_close(td["next", "raw", "rock_thrown_speed"][:, 0], expect)
    assert (td["next", "raw", "rock_thrown_speed"][:, 0] <= td["next", "raw", "rock_speed"][:, 0] + 1e-6).all()

# ---- the env ---------------------------------------------------------------------------------


def _env(overrides=(), n=2):
    env = make_env(compose(["sim=ci", *overrides]), num_envs=n, device="cpu")
    env.set_seed(3)
    return env


def test_failure_penalty_once_at_truncation_and_time_limit():
    env = _env(["task.failure_penalty=3.0", "task.horizon=4"])
    td = env.reset()
    pos = env.world.rock_pos.numpy().copy()
    pos[0, 1] = 1.05  # env 0: rock beyond y_truncate -> failed at step 1; env 1 runs into the time limit
    env.world.rock_pos.assign(pos)
    failure, reward, paper_sum, done = [], [], [], []
    for _ in range(4):
        td = env.step(td.set("action", torch.zeros(2, 3)))
        nxt = td["next"]
        terms = nxt["reward_terms"]
        failure.append(terms["failure"].squeeze(-1).tolist())
        reward.append(nxt["reward"].squeeze(-1))
        paper_sum.append(sum(terms[k] for k in terms.keys() if k != "failure").squeeze(-1))
        done.append(nxt["done"].squeeze(-1).tolist())
        td = env.maybe_reset(env.step_mdp(td))
    assert done[0] == [True, False] and done[3][1]
    assert failure[0] == [-3.0, 0.0] and failure[1] == [0.0, 0.0] and failure[3][1] == -3.0
    for r, p, f in zip(reward, paper_sum, failure):  # the reward is the paper's terms plus the failure term
        np.testing.assert_allclose(r.numpy(), p.numpy() + np.array(f), rtol=1e-5, atol=1e-6)


def test_set_goal_tolerance_changes_c_goal():
    env = _env()
    goal_bonus = []
    for tol in (0.6, 0.2):
        env.set_seed(3)
        td = env.reset()
        env.set_goal_tolerance(tol)
        env.goal[:] = td["raw", "rock_pos"] + torch.tensor([0.3, 0.0])  # 0.3 m from the rock in x
        td = env.step(td.set("action", torch.zeros(2, 3)))
        goal_bonus.append(td["next", "reward_terms", "goal"].squeeze(-1).tolist())
    assert env.goal_tolerance == 0.2
    assert goal_bonus == [[5.0, 5.0], [0.0, 0.0]]
    with pytest.raises(ConfigError, match="^task.delta_prox:"):
        env.set_goal_tolerance(0.0)


def test_episode_safety_metrics_match_the_per_step_values():
    env = _env(["task.horizon=12", "task.cabin_radius=50.0"])  # 50 m: the bucket is always "near the cabin"
    td = env.reset()
    bucket_prev = env.views["bucket_centre_base"].clone()
    energy, ratio, speed = torch.zeros(2), torch.zeros(2), torch.zeros(2)
    push, pull = env.push_limit_kN, env.pull_limit_kN
    for _ in range(12):
        td = env.step(td.set("action", ACTION))
        raw = td["next", "raw"]
        f, v = raw["cylinder_force"], raw["q_speed"]
        energy += (f * v).abs().sum(-1) / 60.0  # kJ
        ratio = torch.maximum(ratio, torch.where(f >= 0, f / push, -f / pull).max(-1).values)
        bucket = env.views["bucket_centre_base"].clone()
        speed = torch.maximum(speed, (bucket - bucket_prev).norm(dim=-1) * 60.0)
        bucket_prev = bucket
        if bool(td["next", "done"].any()):
            break
        td = env.step_mdp(td)
    ep = td["next", "episode"]
    assert td["next", "done"].all()
    np.testing.assert_allclose(ep["energy"].squeeze(-1).numpy(), energy.numpy(), rtol=1e-4)
    np.testing.assert_allclose(ep["max_force_ratio"].squeeze(-1).numpy(), ratio.numpy(), rtol=1e-5)
    np.testing.assert_allclose(ep["max_bucket_speed_near_cabin"].squeeze(-1).numpy(), speed.numpy(), rtol=1e-5)
    # commanded at up to 0.3 m/s per cylinder: the bucket moves (m/s), the cylinders work (kJ), forces are loads
    assert (speed > 0.05).all() and (energy > 0).all() and (ratio > 0).all()
    assert (speed < 6.0).all()  # the linkage amplifies cylinder speed ~10x at most
    bx = td["next", "raw", "bucket_pos"]
    assert torch.isfinite(bx).all()


def test_bucket_speed_near_cabin_is_zero_when_the_bucket_stays_away():
    env = _env(["task.horizon=3", "task.cabin_radius=0.5"])  # the bucket never comes within 0.5 m of the pin
    td = env.reset()
    for _ in range(3):
        td = env.step(td.set("action", ACTION))
        out = td["next"]
        td = env.step_mdp(td)
    assert out["episode", "max_bucket_speed_near_cabin"].squeeze(-1).tolist() == [0.0, 0.0]


def test_evaluate_summary_and_table_report_safety_metrics():
    rows = [{"success": 1.0, "return": 10.0, "energy": 100.0, "max_force_ratio": 0.5, "max_bucket_speed_near_cabin": 0.0,
             "rock_thrown": 0.0, "max_tilt": 0.01, "time_to_goal": 3.0, "length": 500.0, "ever_success": 1.0},
            {"success": 0.0, "return": 4.0, "energy": 300.0, "max_force_ratio": 1.2, "max_bucket_speed_near_cabin": 2.0,
             "rock_thrown": 1.0, "max_tilt": 0.02, "time_to_goal": math.nan, "length": 200.0, "ever_success": 0.0}]
    s = summarise(rows)
    assert s["energy_mean"] == 200.0 and s["energy_std"] == pytest.approx(math.sqrt(2) * 100.0)
    assert (s["max_force_ratio_mean"], s["max_force_ratio_max"]) == (pytest.approx(0.85), 1.2)
    assert (s["max_bucket_speed_near_cabin_mean"], s["max_bucket_speed_near_cabin_max"]) == (1.0, 2.0)
    assert s["rock_thrown_rate"] == 0.5
    table = format_table({"training": {"ppo": s}})
    assert "| 0.50 | 200 ± 141 | 1.00 (max 2.00) | 0.85 (max 1.20) |" in table


# ---- the training loop calls the curriculum once per batch ------------------------------------


class RecordingEnv(PointMassCaptureEnv):
    tolerances: list = []

    def set_goal_tolerance(self, delta_prox):
        RecordingEnv.tolerances.append(round(float(delta_prox), 6))


def test_train_sets_the_curriculum_tolerance_each_batch(tmp_path):
    RecordingEnv.tolerances = []
    cfg = compose([*SMALL, "logger.tensorboard=false", "logger.plots=false", "task.curriculum.enabled=true",
                   "task.curriculum.steps=80"])
    T.train(cfg, tmp_path / "run", make_env=RecordingEnv)
    # 3 batches of 40 frames: before the first, then after 40, 80, 120 frames
    assert RecordingEnv.tolerances == [0.6, 0.4, 0.2, 0.2]


def test_a_training_tolerance_tighter_than_the_judged_one_leaves_validation_at_the_papers(tmp_path):
    """task.train_delta_prox: the training env's C_goal at 0.1 m from the first batch on; the validation env (built
    from the same config, never given a tolerance) judges at task.delta_prox."""
    RecordingEnv.tolerances = []
    cfg = compose([*SMALL, "logger.tensorboard=false", "logger.plots=false", "task.train_delta_prox=0.1",
                   "logger.validate_interval=1", "logger.validate_envs=2", "logger.validate_episodes=2"])
    T.train(cfg, tmp_path / "run", make_env=RecordingEnv)
    assert RecordingEnv.tolerances == [0.1] * 4  # the training env only (before the first batch, then per batch)
    real = make_env(compose(["sim=ci", "device=cpu", "sim.num_envs=1", "task.train_delta_prox=0.1"]))
    assert real.goal_tolerance == pytest.approx(0.2)  # a fresh env (validation, evaluation): the paper's
