"""Human operator mode, headless (SDL dummy video driver): scripted keys drive the machine, episodes are
recorded in the evaluation format and summarised as the scenario table's human row."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from rockrl.config import compose  # noqa: E402
from rockrl.replay import load_episode, load_rows  # noqa: E402
from rockrl.teleop import HUMAN_EPISODE_DIR, KeyScript, action_from_keys, human_table, run_teleop  # noqa: E402

HORIZON = 24


@pytest.fixture(scope="module")
def cfg():
    return compose(["sim=ci", "device=cpu", "+scenario=human", f"task.horizon={HORIZON}", "seed=3"])


def test_key_bindings():
    assert action_from_keys(set()).tolist() == [0, 0, 0]
    assert action_from_keys({"w", "d", "r"}).tolist() == [1, -1, 1]
    assert action_from_keys({"up", "s"}).tolist() == [0, 0, 0]  # opposite keys cancel
    assert action_from_keys({"w", "up"}).tolist() == [1, 0, 0]  # two keys for one direction: still full speed
    assert action_from_keys({"x", "space"}).tolist() == [0, 0, 0]


def test_scripted_episode_records_and_summarises(tmp_path, cfg):
    # boom down for 8 steps, then arm in + bucket curl for 8, then release
    script = KeyScript([(8, {"s"}), (8, {"e", "r"}), (HORIZON, set())])
    saved = run_teleop(cfg.copy(), tmp_path, episodes=1, key_script=script, realtime=False)
    assert [p.name for p in saved] == ["episode_000.npz"]
    ep = load_episode(saved[0])
    assert ep["meta"]["controller"] == "human" and ep["meta"]["scenario"] == "human"
    info = ep["info"]
    assert info["length"] == HORIZON
    a = ep["step"]["action"]
    assert a.shape == (HORIZON, 3)
    np.testing.assert_array_equal(a[:8], np.tile([-1, 0, 0], (8, 1)))
    np.testing.assert_array_equal(a[8:16], np.tile([0, 1, 1], (8, 1)))
    np.testing.assert_array_equal(a[16:], 0)
    # the keys moved the cylinders: the commanded speed x time, unless stalled (then slower, never faster)
    dt = ep["meta"]["control_dt"]
    q = ep["step"]["raw.q"]
    dq_boom = q[7, 0] - q[0, 0]
    assert -0.3 * 7 * dt * 1.01 < dq_boom < -0.3 * 7 * dt * 0.5
    assert q[15, 1] - q[8, 1] > 0.3 * 7 * dt * 0.5 and q[15, 2] - q[8, 2] > 0.2 * 7 * dt * 0.5
    np.testing.assert_allclose(q[-1], q[17], atol=2e-3)  # released: the machine holds still
    # the recorded return is the summed reward, as agent evaluation's episode info
    assert info["return"] == pytest.approx(float(ep["step"]["reward"].sum()), rel=1e-4, abs=1e-3)
    # a second teleop run in the same dir continues the numbering; the human row counts both episodes
    saved2 = run_teleop(cfg.copy(), tmp_path, episodes=1, key_script=KeyScript([(HORIZON, {"w"})]), realtime=False)
    assert saved2[0].name == "episode_001.npz"
    rows = load_rows(tmp_path / HUMAN_EPISODE_DIR)
    assert len(rows) == 2
    table = human_table(tmp_path)
    assert "| human | human | 2 |" in table


def test_escape_quits_and_discards_the_unfinished_episode(tmp_path, cfg):
    script = KeyScript([(3, {"w"})], quit_at_end=True)
    saved = run_teleop(cfg.copy(), tmp_path, episodes=2, key_script=script, realtime=False)
    assert saved == []
    assert list((tmp_path / HUMAN_EPISODE_DIR).glob("*.npz")) == []


def test_realtime_pacing(tmp_path, cfg):
    """At real time an episode takes at least its simulated duration (60 Hz control)."""
    import time

    t0 = time.perf_counter()
    run_teleop(cfg.copy(), tmp_path, episodes=1, key_script=KeyScript([(HORIZON, set())]), realtime=True)
    assert time.perf_counter() - t0 >= HORIZON / 60.0 * 0.95


def test_evaluate_prints_the_human_row(tmp_path, cfg, capsys):
    """``python -m rockrl.evaluate +scenario=human hydra.run.dir=<teleop run dir>``: no checkpoint needed."""
    import json

    from rockrl import evaluate as E

    base = ["+scenario=human", "sim=ci", "device=cpu", f"hydra.run.dir={tmp_path}"]
    with pytest.raises(SystemExit) as exc:  # nothing recorded yet: one-line error naming the key
        E.main(base)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("error: scenario.mode: human: no recorded")
    saved = run_teleop(cfg.copy(), tmp_path, episodes=1, key_script=KeyScript([(HORIZON, {"s"})]), realtime=False)
    E.main(base)
    out = capsys.readouterr().out
    assert "| human | human | 1 |" in out
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["human"]["human"]["episodes"] == 1
    assert report["human"]["human"]["reward_mean"] == pytest.approx(load_episode(saved[0])["info"]["return"])
