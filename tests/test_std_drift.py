"""scripts/std_drift.py: the stand-in's absorbing region freezes a lost point and no other, and the experiment prints
one row per entropy coefficient and seed with the std per action in the states visited."""

import sys

import torch
from tensordict import TensorDict

from rockrl.config import compose, resolve_runtime
from scripts_loader import load_script

std_drift = load_script("std_drift")
sys.modules["std_drift"] = std_drift  # its env_factory names the module: "std_drift:make_env"


def test_a_point_beyond_lost_m_no_longer_moves_and_one_inside_does():
    cfg = resolve_runtime(compose(["sim=ci", "device=cpu", "sim.num_envs=2", "task.horizon=40",
                                   "env_factory=std_drift:make_env"]))
    env = std_drift.LostRegionEnv(cfg)
    env.reset()
    env.pos[0] = env.goal[0] + torch.tensor([0.0, 0.3])  # inside lost_m (0.7 m)
    env.pos[1] = env.goal[1] + torch.tensor([0.0, 0.9])  # beyond it
    before = env.pos.clone()
    env.step(TensorDict({"action": torch.tensor([[1.0, 0.0, 0.0]] * 2)}, [2]))
    moved = (env.pos - before).norm(dim=-1)
    assert moved[0] > 0.04  # 3 m/s x 1/60 s = 0.05 m
    assert moved[1] == 0.0


def test_the_experiment_prints_a_row_per_entropy_and_seed(capsys):
    std_drift.main(["entropy=[0.005,0.0]", "seeds=[0]", "iterations=2", "lost_m=0.3"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 0")]
    assert [r.split("|")[1].strip() for r in rows] == ["0.005", "0.0"]
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert len(cells) == 7
        on_the_way = [float(x) for x in cells[4].split("/")]
        assert all(0.0 < s < 5.0 for s in on_the_way)  # a sampled policy's std, visited on the way
        assert 0.0 <= float(cells[6]) <= 1.0
