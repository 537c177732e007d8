"""The parts of rockrl.train.train() on their own: RunLog, Checkpointer, restore_progress, load_weights (no env, no
training: tests/test_train_pipeline.py runs them together)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from rockrl import train as T
from rockrl.learn.distributed import DistContext
from rockrl.util.checkpoint import load_checkpoint, rng_state
from rockrl.util.errors import CheckpointError
from rockrl.util.stats import EpisodeWindow


def log_cfg(**kw):
    return OmegaConf.create({"log_interval": 2, "csv": True, "tensorboard": False, "progress_bar": False,
                             "trackers": [], **kw})


class Recorder:
    def __init__(self):
        self.scalars = []

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def close(self):
        pass


def row(iteration, **kw):
    return {"iteration": iteration, "frames": 40 * iteration, "wall_s": 1.5 * iteration, "env_steps_per_s": 10.0,
            "success_rate": 0.25, "return_mean": -3.0, "val_return": float("nan"), "fault_episodes": 0, **kw}


def test_runlog_writes_due_rows_to_csv_and_finite_values_to_tensorboard(tmp_path):
    log = T.RunLog(tmp_path, log_cfg(), main=True, resumed_at=None, frames=0, total_iterations=3)
    log.writer = Recorder()
    for i in (1, 2, 3):  # log_interval=2: iteration 2, and 3 (the last)
        log.log(row(i, fault_episodes=i, fault_episodes_nan=i, not_a_column=7.0))
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == T.CSV_COLUMNS
    assert [r["iteration"] for r in rows] == ["2", "3"] and rows[0]["wall_s"] == "3" and rows[0]["val_return"] == "nan"
    tags = {t for t, _, _ in log.writer.scalars}
    assert "train/wall_s" in tags and "train/not_a_column" in tags
    assert "train/val_return" not in tags and "train/iteration" not in tags and "train/frames" not in tags
    assert {s for t, _, s in log.writer.scalars} == {80, 120}  # steps are frames
    assert log.fault_totals["fault_episodes"] == 6  # every iteration counts, logged or not
    log.close()


def test_runlog_on_resume_drops_rows_after_the_checkpoint(tmp_path):
    log = T.RunLog(tmp_path, log_cfg(log_interval=1), main=True, resumed_at=None, frames=0, total_iterations=4)
    for i in (1, 2, 3):
        log.log(row(i))
    T.RunLog(tmp_path, log_cfg(log_interval=1), main=True, resumed_at=2, frames=80, total_iterations=4)
    with open(tmp_path / "metrics.csv", newline="") as f:
        assert [r["iteration"] for r in csv.DictReader(f)] == ["1", "2"]
    T.RunLog(tmp_path / "other", log_cfg(), main=False, resumed_at=None, frames=0, total_iterations=1)
    assert not (tmp_path / "other").exists()  # rank > 0 writes nothing


def checkpointer(tmp_path, dist=DistContext(), marks=(), best=None):
    net = torch.nn.Linear(2, 1)
    calls = []

    def contents(extra):
        calls.append(1)
        return {"optimizer": {}, "frames": 0, "iteration": len(calls), "rng": rng_state(), "config": {}, **extra,
                "wall_s": 0.0}

    ck = T.Checkpointer(tmp_path, dist, lambda: {"policy": net.state_dict(), "value": net.state_dict()}, contents,
                        lambda: best, marks)
    return ck, calls


def test_checkpointer_writes_each_wall_snapshot_once_and_only_past_its_mark(tmp_path):
    ck, calls = checkpointer(tmp_path, marks=[100, 20])
    ck.save_wall_snapshots(10.0)
    assert not (tmp_path / "checkpoints").exists()
    ck.save_wall_snapshots(25.0)
    ck.save_wall_snapshots(50.0)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["wall_20s.pt"]
    assert load_checkpoint(tmp_path / "checkpoints" / "wall_20s.pt")["iteration"] == 1 and len(calls) == 1
    ck.save_wall_snapshots(1000.0)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["wall_100s.pt", "wall_20s.pt"]


def test_checkpointer_best_and_last_carry_the_validation_best(tmp_path):
    best = {"success": 0.5, "return": -1.0, "iteration": 3}
    ck, _ = checkpointer(tmp_path, best=best)
    assert ck.save() == tmp_path / "checkpoints" / "last.pt"
    ck.save_best(best, frames=120)
    last, bp = load_checkpoint(tmp_path / "checkpoints" / "last.pt"), load_checkpoint(tmp_path / "checkpoints" / "best.pt")
    assert {"policy", "value", "iteration", "wall_s", "val_best"} <= set(last) and "rng_ranks" not in last
    assert bp["val_best"] == best and bp["iteration"] == 2
    assert json.loads((tmp_path / "best.json").read_text()) == {**best, "frames": 120}
    assert not list((tmp_path / "checkpoints").glob(".*tmp*"))  # atomic: no temp file left


def test_checkpointer_on_another_rank_writes_nothing(tmp_path):
    ck, calls = checkpointer(tmp_path, dist=DistContext(rank=1), marks=[0])
    path = ck.save(collective=False)
    ck.save_best({"success": 1.0, "return": 0.0, "iteration": 1}, frames=1)
    ck.save_wall_snapshots(5.0)
    assert path == tmp_path / "checkpoints" / "last.pt" and not (tmp_path / "checkpoints").exists()
    assert not (tmp_path / "best.json").exists() and calls == []


def test_restore_progress_resumes_counters_window_and_rng(tmp_path):
    cfg = OmegaConf.create({"seed": 3})
    window = EpisodeWindow(4)
    assert T.restore_progress(cfg, DistContext(), None, window) == (0, 0) and window.total == 0
    fresh = torch.rand(3)
    T.restore_progress(cfg, DistContext(), None, window)
    assert torch.equal(torch.rand(3), fresh)  # seeded with cfg.seed
    saved = EpisodeWindow(4)
    saved.add(success=np.array([1.0, 0.0]))
    state, expected = rng_state(), torch.rand(2)
    got = T.restore_progress(cfg, DistContext(), {"iteration": 5, "frames": 200, "rng": state,
                                                  "episode_window": saved.state_dict()}, window)
    assert got == (5, 200) and window.total == 2 and window.mean("success") == 0.5
    assert torch.equal(torch.rand(2), expected)


def test_load_weights_rejects_networks_that_do_not_fit_in_one_line():
    actor, critic = torch.nn.Linear(3, 2), torch.nn.Linear(3, 1)
    state = {"policy": torch.nn.Linear(4, 2).state_dict(), "value": critic.state_dict()}
    with pytest.raises(CheckpointError) as exc:
        T.load_weights(state, "run/checkpoints/last.pt", actor, critic)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("run/checkpoints/last.pt: networks do not match the config")
    with pytest.raises(CheckpointError):  # resuming needs the optimizer state
        T.load_weights({"policy": actor.state_dict(), "value": critic.state_dict()}, "x", actor, critic,
                       torch.optim.Adam(actor.parameters()))


def _throw_batch(speed, done, scale=None):
    """A collected batch [envs, steps] with the keys ThrowTracker reads (and a per-step std)."""
    from tensordict import TensorDict

    speed, done = torch.tensor(speed, dtype=torch.float32), torch.tensor(done, dtype=torch.bool)
    n, t = speed.shape
    td = TensorDict({"next": TensorDict({"raw": TensorDict({"rock_thrown_speed": speed[..., None]}, [n, t]),
                                         "done": done[..., None]}, [n, t])}, [n, t])
    if scale is not None:
        td.set("scale", torch.tensor(scale, dtype=torch.float32))
    return td


def test_throw_tracker_marks_the_steps_after_a_throw_across_batches_until_the_episode_ends():
    from rockrl.train import ThrowTracker

    tracker = ThrowTracker(thrown_speed=4.0)
    # env 0 throws at step 1 of the first batch; env 1 never does; env 0's episode ends at step 1 of the second
    first = tracker.after_throw(_throw_batch([[0.0, 5.0, 1.0], [3.9, 0.0, 0.0]], [[0, 0, 0], [0, 0, 0]]))
    assert first.tolist() == [[False, False, True], [False, False, False]]  # the throw's own step acts from before
    second = tracker.after_throw(_throw_batch([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [[0, 1, 0], [0, 0, 0]]))
    assert second.tolist() == [[True, True, False], [False, False, False]]  # carried over; the new episode is fresh
    # a throw on the step that ends the episode does not reach the next one
    third = tracker.after_throw(_throw_batch([[0.0, 9.0, 0.0], [0.0, 0.0, 0.0]], [[0, 1, 0], [0, 0, 0]]))
    assert third.tolist() == [[False, False, False], [False, False, False]]


def test_throw_std_columns_split_the_sampled_std_by_the_throw():
    from rockrl.config import compose
    from rockrl.learn.ppo import make_actor
    from rockrl.train import throw_std_columns

    actor = make_actor(17, 3, compose(["sim=ci", "ppo=scratch"]).ppo, "cpu")  # ppo=scratch: the std per state
    scale = [[[0.2, 0.2, 0.2], [0.2, 0.2, 0.2], [3.0, 3.0, 3.0]], [[0.4, 0.4, 0.4], [0.4, 0.4, 0.4], [0.4, 0.4, 0.4]]]
    data = _throw_batch([[0.0] * 3, [0.0] * 3], [[0] * 3, [0] * 3], scale)
    after = torch.tensor([[False, False, True], [False, False, False]])
    cols = throw_std_columns(actor, data, after)
    assert cols["action_std_after_throw"] == pytest.approx(3.0)
    assert cols["action_std_before_throw"] == pytest.approx((0.2 * 2 + 0.4 * 3) / 5)
    assert cols["after_throw_share"] == pytest.approx(1 / 6)
    none = throw_std_columns(actor, data, torch.zeros(2, 3, dtype=torch.bool))
    assert math.isnan(none["action_std_after_throw"]) and none["after_throw_share"] == 0.0
    assert all(math.isnan(v) for v in throw_std_columns(actor, data, None).values())  # no raw key: no figure
