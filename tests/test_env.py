"""RockCaptureEnv tests (CPU, sim=ci): specs, reward terms, goal disc, truncation, masked reset, seeding,
random-policy episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rockrl.config import compose, default_config
from rockrl.task.env import RockCaptureEnv, make_env
from rockrl.task.randomization import RandomizationParams, initial_q_from_table, project_onto_disc, sample_goal
from rockrl.task.reward import RewardParams, goal_condition, paper_reward


@pytest.fixture(scope="module")
def cfg():
    return compose(["sim=ci"])


@pytest.fixture(scope="module")
def env(cfg):
    return make_env(cfg, num_envs=2, device="cpu")


def test_check_env_specs(env):
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == torch.Size([2, 17])
    assert env.action_spec.shape == torch.Size([2, 3])


def test_raw_state_and_episode_record_are_copies_of_the_world_and_counters_key_by_key(env):
    """The step's raw quantities and episode record are packed into one copy each (rockrl.task.env.split_columns):
    every key holds its own quantity, and a later world step or counter update leaves them as they were."""
    td = env.step(env.reset().set("action", torch.full((2, 3), 0.5)))["next"]
    raw, ep, v = td["raw"], td["episode"], env.views
    expected = {"q": v["q"], "q_speed": v["q_speed"], "q_speed_cmd": v["q_speed_cmd"],
                "cylinder_force": v["cylinder_force_kN"], "bucket_pos": v["bucket_centre_base"][:, [0, 2]],
                "rock_pos": v["rock_pos_base"][:, [0, 2]], "rock_y": v["rock_pos_base"][:, 1:2], "goal": env.goal,
                "pitch": v["pitch_roll"][:, :1], "roll": v["pitch_roll"][:, 1:],
                "rock_speed": v["rock_vel"].norm(dim=-1, keepdim=True)}
    for k, want in expected.items():
        assert torch.equal(raw[k], want.to(raw[k].dtype)), k
    assert torch.equal(ep["length"][:, 0], env.step_count.float()) and torch.equal(ep["return"][:, 0], env.ep_return)
    for i, name in enumerate(("distance_x", "distance_z")):
        assert torch.equal(ep[f"term_{name}"][:, 0], env.ep_terms[:, i])
    q, ret = raw["q"].clone(), ep["return"].clone()
    env.step(td.exclude("raw", "episode").set("action", torch.full((2, 3), -0.5)))
    assert torch.equal(raw["q"], q) and torch.equal(ep["return"], ret)  # copies, not views of the live state


def test_split_columns_gives_views_in_order():
    from rockrl.task.env import split_columns

    packed = torch.arange(12.0).reshape(2, 6)
    out = split_columns(packed, {"a": 1, "b": 3, "c": 2})
    assert list(out) == ["a", "b", "c"] and [t.shape[1] for t in out.values()] == [1, 3, 2]
    assert torch.equal(out["b"], packed[:, 1:4]) and out["c"].data_ptr() == packed[:, 4:].data_ptr()


def test_reward_terms_match_hand_calculation():
    p = RewardParams.from_cfg(default_config().task)
    rock = torch.tensor([[-7.1, 1.45], [-9.0, -0.5]])
    goal = torch.tensor([[-7.0, 1.5], [-7.0, 1.5]])
    a = torch.tensor([[0.5, -0.2, 0.1], [1.0, 1.0, -1.0]])
    a_prev = torch.tensor([[0.4, -0.2, 0.3], [0.0, 0.0, 0.0]])
    f = torch.tensor([[800.0, -150.0, 40.0], [900.0, 200.0, -50.0]])
    pitch = torch.tensor([0.05, 0.2])
    roll = torch.tensor([-0.02, 0.0])
    r, terms, c = paper_reward(rock, goal, a, a_prev, f, pitch, roll, p)
    # env 0 by hand: inside the goal square and the tilt band
    e0 = (-(0.1**2) / 13 - 0.05**2 / 8 - ((0.5 * 800) ** 2 + (0.2 * 150) ** 2 + (0.1 * 40) ** 2) / 120000.0
          - (0.1**2 + 0.2**2) / 12 - (0.05**2 + 0.02**2) / 1 + 5.0)
    e1 = (-(2.0**2) / 13 - 2.0**2 / 8 - (900.0**2 + 200.0**2 + 50.0**2) / 120000.0 - 3.0 / 12 - 0.2**2)
    assert r[0].item() == pytest.approx(e0, rel=1e-5)
    assert r[1].item() == pytest.approx(e1, rel=1e-5)
    assert c.tolist() == [True, False]
    assert terms["energy"][0].item() == pytest.approx(-((400.0**2 + 30.0**2 + 4.0**2) / 120000.0), rel=1e-6)
    assert sum(t for t in terms.values())[1].item() == pytest.approx(r[1].item())


def test_goal_condition_edges():
    goal = torch.tensor([[-7.0, 1.5]] * 4)
    rock = torch.tensor([[-7.19, 1.5], [-7.21, 1.5], [-7.0, 1.69], [-7.0, 1.5]])
    pitch = torch.tensor([0.0, 0.0, 0.0, 0.1])
    c = goal_condition(rock, goal, pitch, torch.zeros(4), 0.2, 0.1)
    assert c.tolist() == [True, False, True, False]  # strict inequalities, as in the paper


def test_goal_disc_projection():
    p = RandomizationParams.from_cfg(default_config().randomization)
    gen = torch.Generator().manual_seed(0)
    g = sample_goal(20000, p, gen, "cpu")
    d = (g - torch.tensor(p.goal_mean)).norm(dim=-1)
    assert d.max().item() <= p.goal_disc_radius + 1e-5
    on_edge = (d > p.goal_disc_radius - 1e-5).float().mean().item()
    # P(|N(0, 0.1^2 I)| > 0.3) = exp(-0.3^2 / (2 * 0.1^2)) = exp(-4.5) = 1.1 %
    assert on_edge == pytest.approx(math.exp(-4.5), abs=0.004)
    inside = torch.tensor([[-7.1, 1.5]])
    assert torch.equal(project_onto_disc(inside, torch.tensor([-7.0, 1.5]), 0.3), inside)
    far = project_onto_disc(torch.tensor([[-8.0, 1.5]]), torch.tensor([-7.0, 1.5]), 0.3)
    assert torch.allclose(far, torch.tensor([[-7.3, 1.5]]))


def test_initial_q_table_lookup(env):
    edges, rows = env.world.machine.initial_q_table()
    x = torch.tensor([-7.5, -8.0, -8.01, -9.7, -11.49, -11.5, -11.6])
    q = initial_q_from_table(x, torch.tensor(edges, dtype=torch.float32), torch.tensor(rows, dtype=torch.float32))
    ref = env.world.machine.initial_q_for_rock_x(x.numpy())
    np.testing.assert_allclose(q.numpy(), ref, atol=1e-6)
    np.testing.assert_allclose(q[0].numpy(), [0.13, 0.24, -0.88], atol=1e-6)  # paper: x >= -8.0
    np.testing.assert_allclose(q[-1].numpy(), [-0.16, -0.80, -0.78], atol=1e-6)  # paper: x < -11.5


def test_truncation_when_rock_leaves_the_workspace(env):
    td = env.reset()
    pos = env.world.rock_pos.numpy().copy()
    pos[0, 1] = 1.05  # |y| > 1.0 (clear of the side wall at 1.6)
    pos[1, 0] = -13.2  # x < -13.0
    env.world.rock_pos.assign(pos)
    td = env.step(td.set("action", torch.zeros(2, 3)))
    assert td["next", "truncated"].squeeze(-1).tolist() == [True, True]
    # the episode's rock_goal_dx/dz: the rock CoM minus the goal at its last step (what C_proximity judges)
    nxt = td["next"]
    ep, goal = nxt["episode"], nxt["raw", "goal"]
    torch.testing.assert_close(torch.cat([ep["rock_goal_dx"], ep["rock_goal_dz"]], dim=-1), nxt["raw", "rock_pos"] - goal)
    assert ep["rock_goal_dx"][1].item() + goal[1, 0].item() < -13.0  # env 1: the rock past the x bound
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(2, 3)))
    assert td["next", "truncated"].squeeze(-1).tolist() == [False, False]


def test_masked_reset_changes_only_masked_rows(env):
    td = env.reset()
    action = torch.tensor([[0.5, -0.5, 0.2], [0.5, -0.5, 0.2]])
    for _ in range(3):
        td = env.step(td.set("action", action))["next"]
    obs_before = td["observation"].clone()
    rock_before = env.world.rock_pos.numpy().copy()
    out = env.reset(td.clone().set("_reset", torch.tensor([[True], [False]])))
    assert torch.equal(out["observation"][1], obs_before[1])
    # the simulated state of the unmasked env is untouched, not only the returned observation
    assert torch.equal(env.normalise(env.raw_state())[1], obs_before[1])
    assert not torch.equal(out["observation"][0], obs_before[0])
    np.testing.assert_array_equal(env.world.rock_pos.numpy()[1], rock_before[1])
    assert env.step_count.tolist() == [0, 3]


def _rollout_obs(cfg, seed: int, steps: int = 50):
    env = RockCaptureEnv(cfg, num_envs=2, device="cpu")
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    obs = [td["observation"].clone()]
    for _ in range(steps):
        td.set("action", 2 * torch.rand(2, 3, generator=gen) - 1)
        td = env.step(td)["next"]
        obs.append(td["observation"].clone())
    return torch.stack(obs)


def test_same_seed_same_first_50_steps(cfg):
    a = _rollout_obs(cfg, 7)
    b = _rollout_obs(cfg, 7)
    assert torch.equal(a, b)
    c = _rollout_obs(cfg, 8, steps=2)
    assert not torch.equal(a[:3], c)


def test_random_policy_runs_two_episodes():
    # 60-step episodes: the auto-reset at the horizon is what this checks, not the length (500 steps cost 40 s)
    env = make_env(compose(["sim=ci", "task.horizon=60"]), num_envs=2, device="cpu")
    env.set_seed(0)
    ro = env.rollout(2 * env.horizon, break_when_any_done=False)  # auto-resets finished envs
    done = ro["next", "done"].squeeze(-1)
    assert done.sum(1).min().item() >= 2  # rollout is [env, time]
    ep_len = ro["next", "episode", "length"].squeeze(-1)[done]
    assert (ep_len <= env.horizon).all() and (ep_len >= 1).all()
    assert torch.isfinite(ro["next", "reward"]).all()
    assert torch.isfinite(ro["next", "observation"]).all()
    assert ro["next", "observation"].abs().max() <= 1.0


def test_the_env_step_makes_the_host_wait_for_nothing():
    """RockCaptureEnv._step (the world's own step skipped) reads no tensor back to the host: on a GPU such a read
    would drain the queue every control step, so the host could not launch the next step's work while this one
    runs. Counted over steps in which the episodes reach their end (a 3-step horizon)."""
    from torch.profiler import ProfilerActivity, profile

    from rockrl.bench import _world_step_replaced
    from scripts_loader import load_script

    waits_for_gpu = {f"aten::{op}" for op in load_script("host_ops", "dev").SYNC_OPS}  # the ops dev/host_ops counts

    env = make_env(compose(["sim=ci", "task.horizon=3"]), num_envs=2, device="cpu")
    action = torch.zeros(env.batch_size[0], 3)
    td = env.reset()
    ended = []
    with torch.no_grad(), _world_step_replaced(env.world, lambda: None):
        env._step(td.set("action", action))  # first call: lazy set-up outside the count
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(4):
                ended.append(env._step(td.set("action", action))["done"].clone())
    waits = {e.key: e.count for e in prof.key_averages() if e.key in waits_for_gpu}
    assert waits == {}, waits
    assert torch.stack(ended).any()  # the counted steps include an episode's last
    # the probe sees a read when there is one
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        bool(torch.zeros(2).any())
    assert any(e.key == "aten::_local_scalar_dense" for e in prof.key_averages())
