"""scripts/episode_anatomy.py: one row per env of a deterministic episode, consistent with the env's own episode
info (CPU, sim=ci, the shipped policy, 5 steps)."""

from __future__ import annotations

import json

import pytest

from scripts_loader import load_script


def test_anatomy_rows_agree_with_the_episode_info_and_are_written(tmp_path, capsys):
    from rockrl.evaluate import SHIPPED_POLICY, load_policy
    from rockrl.learn.ppo import action_std

    anatomy = load_script("episode_anatomy")
    out = tmp_path / "anatomy.json"
    shipped_std = action_std(load_policy(SHIPPED_POLICY, 17, 3, "cpu"))  # exp of its learned log-std vector
    rows = anatomy.main(["sim=ci", "device=cpu", "sim.num_envs=2", "task.horizon=5", "task.delta_prox=50.0",
                         "task.curriculum.start_delta_prox=50.0",
                         f"out={out}"])
    assert [r["env"] for r in rows] == [0, 1]
    for r in rows:  # a 50 m tolerance: the rock is "near the goal" on every step, and succeeds
        assert r["success"] and (r["first_near_goal"], r["last_near_goal"], r["steps_near_goal"]) == (1, 5, 5)
        assert r["thrown_at"] is None and len(r["rock_offset_xz"]) == 2 and r["rock_to_bucket"] >= 0
        assert all(0.0 <= f <= 1.0 for f in r["saturated"])
        # near the goal from step 1: no step before it; the shipped policy's learned std (global) on every step
        assert r["std_before_goal"] is None and r["std_near_goal"] == pytest.approx(shipped_std, abs=1e-3)
        assert r["std_before_goal_per_cylinder"] is None
        # no step on the way; a rock 50 m from passing the goal never passes it
        assert r["saturated_on_the_way"] is None and r["passed_goal_at"] is None and r["z_offset_passing"] is None
        assert sum(r["std_near_goal_per_cylinder"]) / 3 == pytest.approx(r["std_near_goal"], abs=2e-3)
        assert all(0.0 <= f <= 1.0 for f in r["into_stop_near_goal_per_cylinder"])
        # every step is either into an end stop or free, per cylinder; the shipped std is one vector
        for c in range(3):
            split = [v for v in (r["std_into_stop_per_cylinder"][c], r["std_free_per_cylinder"][c]) if v is not None]
            assert split and all(v == pytest.approx(r["std_near_goal_per_cylinder"][c], abs=2e-3) for v in split)
    assert json.loads(out.read_text())["rows"] == rows
    assert "success 2/2" in capsys.readouterr().out
    # thrown by the env's own criterion: at a 0.3 m/s bar the dropped rock counts in both, on its first steps
    slow = anatomy.main(["sim=ci", "device=cpu", "sim.num_envs=2", "task.horizon=5", "task.rock_thrown_speed=0.3"])
    assert all(r["rock_thrown"] and r["thrown_at"] is not None for r in slow)
    assert all((r["thrown_at"] is not None) == r["rock_thrown"] for r in rows)
    # policy_action=sample draws from the Gaussian (as in training): other commands on the same episodes
    short = ["sim=ci", "device=cpu", "sim.num_envs=2", "task.horizon=5"]
    mean_twice = [[r["mean_command"] for r in anatomy.main(short)] for _ in range(2)]
    sampled = [r["mean_command"] for r in anatomy.main([*short, "policy_action=sample"])]
    assert mean_twice[0] == mean_twice[1] and sampled != mean_twice[0]
    assert all(-1.0 <= c <= 1.0 for row in sampled for c in row)


def test_into_end_stop_is_a_command_the_stroke_cannot_follow():
    import torch

    anatomy = load_script("episode_anatomy")
    lo, hi = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 3.0, 4.0])
    q = torch.tensor([[1.0, 3.0, 3.5],     # boom at its retraction stop, arm at its extension stop, bucket mid-stroke
                      [1.004, 2.996, 3.0]])  # within the tolerance of the boom's and the arm's stops; bucket at its min
    a = torch.tensor([[-1.0, 0.5, 1.0],
                      [0.3, 1.0, -0.2]])
    got = anatomy.into_end_stop(q, a, lo, hi, tol=0.005)
    assert got.tolist() == [[True, True, False],   # mid-stroke: any command moves the bucket
                            [False, True, True]]   # the boom commanded away from its stop moves
    assert not anatomy.into_end_stop(q, torch.zeros_like(a), lo, hi).any()  # no command, nothing pushed


def test_passed_goal_is_beyond_the_goal_in_the_direction_of_travel():
    import numpy as np

    anatomy = load_script("episode_anatomy")
    # two envs: one starts 3 m short of the goal (offset -3), one 2 m past it on the other side (offset +2)
    start = np.array([-3.0, 2.0])
    offsets = np.array([[-1.0, 1.0],    # both on their way
                        [0.15, -0.1],   # env 0 past the goal by less than the tolerance; env 1 just past it
                        [0.5, -0.5]])   # both past it by more
    got = anatomy.passed_goal(offsets, start[None], tol=0.2)
    assert got.tolist() == [[False, False], [False, False], [True, True]]


def test_anatomy_bad_checkpoint_is_one_line(tmp_path, capsys):
    anatomy = load_script("episode_anatomy")
    with pytest.raises(SystemExit) as exc:
        anatomy.main(["sim=ci", "device=cpu", f"checkpoint={tmp_path / 'none.pt'}"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert exc.value.code == 2 and len(err) == 1 and "none.pt" in err[0]
