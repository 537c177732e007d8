"""Sim-to-real features (rockrl.task.realism): dead time, first-order lag, observation noise, rock estimate."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rockrl.config import complete, compose, default_config
from rockrl.task.env import make_env
from rockrl.util.errors import ConfigError
from rockrl.task.realism import Actuation, RealismParams, RockEstimate, observation_noise


def _realism(**changes) -> RealismParams:
    """The shipped realism (the paper's: exact) with ``changes``."""
    return dataclasses.replace(RealismParams.from_cfg(default_config().realism), **changes)

DT = 1.0 / 60.0


def _actuation(delay, tau, n=2):
    p = _realism(delay_steps=(delay, delay), time_constant=(tau, tau))
    a = Actuation(p, n, DT, torch.Generator().manual_seed(0), "cpu")
    a.reset(torch.ones(n, dtype=torch.bool))
    return a


def test_dead_time_delays_the_command_by_whole_steps():
    a = _actuation(3, 0.0)
    cmds = [torch.full((2, 3), float(k)) for k in range(1, 9)]
    out = [a(c)[0, 0].item() for c in cmds]
    assert out == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_first_order_lag_step_response():
    tau = 0.1
    a = _actuation(0, tau)
    one = torch.ones(2, 3)
    for k in range(1, 31):
        v = a(one)[0, 0].item()
        assert v == pytest.approx(1.0 - math.exp(-k * DT / tau), abs=1e-6)


def test_masked_reset_clears_only_masked_envs():
    a = _actuation(2, 0.05)
    for _ in range(5):
        a(torch.ones(2, 3))
    a.reset(torch.tensor([True, False]))
    assert torch.all(a.speed[0] == 0) and torch.all(a.speed[1] > 0)
    assert torch.all(a.buffer[0] == 0) and torch.all(a.buffer[1] == 1)


def test_observation_noise_and_rock_estimate_statistics():
    gen = torch.Generator().manual_seed(1)
    obs = torch.zeros(20000, 17)
    noisy = observation_noise(obs, 0.05, gen)
    assert noisy.std().item() == pytest.approx(0.05, rel=0.02)
    assert noisy.abs().max() <= 1.0
    est = RockEstimate(_realism(rock_noise_std=0.05, rock_dropout=0.0), 20000, gen, "cpu")
    rock = torch.tensor([[-9.0, -0.9]]).repeat(20000, 1)
    e = est(rock)
    assert (e - rock).std(0).tolist() == pytest.approx([0.05, 0.05], rel=0.03)
    frozen = RockEstimate(_realism(rock_dropout=1.0), 4, gen, "cpu")
    frozen.reset(torch.ones(4, dtype=torch.bool), rock[:4])
    assert torch.equal(frozen(rock[:4] + 1.0), rock[:4])  # never refreshed: holds the reset estimate


def test_env_with_sim2real_realism():
    env = make_env(compose(["sim=ci", "realism=sim2real"]), num_envs=2, device="cpu")
    check_env_specs(env)
    td = env.reset()
    td = env.step(td.set("action", torch.ones(2, 3)))["next"]
    # the first command is still in the dead time (>= 1 step) of both envs
    assert torch.all(torch.as_tensor(env.world.q_speed_cmd.numpy()) == 0)
    assert not torch.equal(td["observation"], env.normalise(env.raw_state()))  # noisy view, exact raw


def test_paper_realism_is_exact():
    env = make_env(compose(["sim=ci"]), num_envs=1, device="cpu")
    assert not env.realism.active
    td = env.reset()
    td = env.step(td.set("action", torch.tensor([[0.5, -0.5, 0.5]])))["next"]
    assert torch.allclose(torch.as_tensor(env.world.q_speed_cmd.numpy()), torch.tensor([[0.15, -0.15, 0.1]]))
    assert torch.equal(td["observation"], env.normalise(env.raw_state()))


def test_bad_realism_values_name_the_key():
    with pytest.raises(ConfigError, match="realism.observation.rock_dropout"):
        make_env(compose(["sim=ci", "realism=sim2real", "realism.observation.rock_dropout=2.0"]), num_envs=1,
                 device="cpu")
    with pytest.raises(ConfigError, match="realism.actuation.delay_steps"):
        RealismParams.from_cfg(complete({"actuation": {"delay_steps": [3, 1]}}, "realism"))
