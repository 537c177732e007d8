"""Flow- and power-limited hydraulic supply (rockrl.task.realism.PumpLimit, realism.hydraulics)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from rockrl.config import compose, default_config
from rockrl.task.env import make_env
from rockrl.util.errors import ConfigError
from rockrl.task.realism import Actuation, HydraulicParams, PumpLimit, RealismParams
from rockrl.sim.excavator import ExcavatorParams

P_RELIEF = 35.0e6  # Pa, conf/machine/cat365.yaml
# bore / rod (m) and count of boom, arm, bucket (conf/machine/cat365.yaml), for hand-computed areas
BORE = (0.190, 0.215, 0.190)
ROD = (0.130, 0.150, 0.130)
COUNT = (2, 1, 1)
A_EXT = torch.tensor([math.pi / 4 * b * b * n for b, n in zip(BORE, COUNT)])
A_RET = torch.tensor([math.pi / 4 * (b * b - r * r) * n for b, r, n in zip(BORE, ROD, COUNT)])


@pytest.fixture(scope="module")
def pump():
    machine = ExcavatorParams.from_cfg(compose([]).machine)
    return PumpLimit.for_machine(HydraulicParams.from_cfg({**default_config().realism.hydraulics, "enabled": True}), machine,
                                P_RELIEF, "cpu")


def test_areas_come_from_the_machine_cylinders(pump):
    torch.testing.assert_close(pump.area_extend, A_EXT, rtol=1e-6, atol=0)
    torch.testing.assert_close(pump.area_retract, A_RET, rtol=1e-6, atol=0)


def test_single_cylinder_within_limits_is_unchanged(pump):
    speed = torch.tensor([[0.0, 0.0, 0.1], [0.0, -0.2, 0.0]])  # 170 and 433 L/min, well below 860
    force = torch.tensor([[0.0, 0.0, 300.0], [0.0, -500.0, 0.0]])  # 30 kW and 100 kW, below 0.85 x 320
    assert torch.equal(pump(speed, force), speed)


def test_flow_sum_is_capped_exactly_and_shared_in_proportion(pump):
    speed = torch.tensor([[0.3, 0.3, 0.2], [-0.3, -0.3, -0.2], [0.3, -0.1, 0.0]])
    out = pump(speed, torch.zeros(3, 3))  # no load: only the flow limit acts
    demanded = (speed.abs() * torch.where(speed >= 0, A_EXT, A_RET)).sum(-1) * 60000.0  # L/min
    assert demanded[0] > 2000 and demanded[1] > 1000  # all at full speed: 2014 (extending), 1059 L/min vs 860
    delivered = pump.flows(out).sum(-1) * 60000.0
    torch.testing.assert_close(delivered[:2], torch.full((2,), 860.0), rtol=1e-6, atol=0)
    torch.testing.assert_close(out[:2], speed[:2] * (860.0 / demanded[:2]).unsqueeze(-1), rtol=1e-6, atol=0)
    # row 2: 1021 + 258 L/min (boom up, arm in on its annulus) > 860 as well
    assert delivered[2].item() == pytest.approx(860.0, rel=1e-6)


def test_power_cap_with_a_known_load(pump):
    """Boom raising 0.2 m/s (680 L/min: within the flow) against 1800 kN: 360 kW > 0.85 x 320 = 272 kW."""
    speed = torch.tensor([[0.2, 0.0, 0.0], [-0.2, 0.0, 0.0]])
    force = torch.tensor([[1800.0, 0.0, 0.0], [1800.0, 0.0, 0.0]])  # row 1: the load lowers the boom
    out = pump(speed, force)
    assert out[0, 0].item() == pytest.approx(0.2 * 272.0 / 360.0, rel=1e-6)
    assert pump.power_kw(out, force)[0].item() == pytest.approx(272.0, rel=1e-6)
    assert torch.equal(out[1], speed[1])  # overrunning load: flow (362 L/min) but no pump pressure, no cap
    # flow and power limits together: the tighter one wins
    both = pump(torch.tensor([[0.3, 0.3, 0.0]]), torch.tensor([[600.0, 600.0, 0.0]]))
    flow_scale = 860.0 / ((0.3 * A_EXT[0] + 0.3 * A_EXT[1]).item() * 60000.0)
    power_scale = 272.0 / 360.0
    assert both[0, 0].item() == pytest.approx(0.3 * min(flow_scale, power_scale), rel=1e-6)


def test_pump_after_dead_time_and_lag_in_the_env():
    """realism=sim2real_hydraulics with a fixed 2-step dead time and 50 ms lag: the world executes
    pump(lagged command, last measured force) every step; full commands end on the flow cap."""
    cfg = compose(["sim=ci", "realism=sim2real_hydraulics", "realism.actuation.delay_steps=[2,2]",
                   "realism.actuation.time_constant=[0.05,0.05]", "realism.observation.noise_std=0.0"])
    env = make_env(cfg, num_envs=2, device="cpu")
    assert env.pump is not None
    td = env.reset()
    ref = Actuation(dataclasses.replace(RealismParams.from_cfg(default_config().realism), delay_steps=(2, 2),
                                        time_constant=(0.05, 0.05)), 2, env.world.control_dt,
                    torch.Generator().manual_seed(0), "cpu")
    ref.reset(torch.ones(2, dtype=torch.bool))
    action = torch.tensor([[1.0, 1.0, 1.0], [1.0, -1.0, 0.5]])
    executed = []
    for _ in range(8):
        force = env.views["cylinder_force_kN"].clone()
        expected = env.pump(ref(action * env.action_scale), force)
        td = env.step(td.set("action", action))["next"]
        got = env.views["q_speed_cmd"].clone()
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-7)
        executed.append(got)
    assert torch.all(executed[0] == 0) and torch.all(executed[1] == 0)  # dead time
    assert torch.all(executed[2] != 0)
    # by step 8 the lagged demand (1 - e^(-6 dt / tau) = 86 % of full speed) exceeds the pumps' flow
    assert pump_flow_lpm(env, executed[-1])[0].item() == pytest.approx(860.0, rel=1e-5)


def pump_flow_lpm(env, speed):
    return env.pump.flows(speed).sum(-1) * 60000.0


def test_hydraulics_off_by_default_and_bad_values_name_the_key():
    assert RealismParams.from_cfg(compose([]).realism).hydraulics is None
    assert RealismParams.from_cfg(compose(["realism=sim2real"]).realism).hydraulics is None
    with pytest.raises(ConfigError, match="realism.hydraulics.max_flow_lpm"):
        RealismParams.from_cfg(compose(["realism=sim2real_hydraulics", "realism.hydraulics.max_flow_lpm=0"]).realism)
    with pytest.raises(ConfigError, match="realism.hydraulics.pump_efficiency"):
        RealismParams.from_cfg(compose(["realism.hydraulics.enabled=true",
                                        "realism.hydraulics.pump_efficiency=1.5"]).realism)
