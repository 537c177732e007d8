"""What a newcomer meets on the command line: a run dir holding another run is not overwritten, a failed command
leaves no empty run dir, the log holds what the console showed, every JSON file is strict, the episode count and
the written files are printed, the first kernel compile is announced. Stand-in env (tests/test_train_pipeline.py):
no simulation."""

from __future__ import annotations

import json
import math

import pytest

from rockrl import evaluate as E
from rockrl import train as T
from rockrl.util.checkpoint import load_checkpoint
from rockrl.util.jsonio import dumps, strict, write_json

try:
    from test_train_pipeline import FACTORY, SMALL
    from test_config import make_conf_copy
except ImportError:
    from tests.test_train_pipeline import FACTORY, SMALL
    from tests.test_config import make_conf_copy


@pytest.fixture(scope="module")
def conf_dir(tmp_path_factory):
    return make_conf_copy(tmp_path_factory.mktemp("conf") / "conf")


def train_cli(conf_dir, *extra):
    T.main(["--config-dir", str(conf_dir), *SMALL, "ppo.total_steps=40", *extra])


def error_lines(capsys):
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]


def test_train_refuses_a_run_dir_with_another_runs_checkpoint(conf_dir, tmp_path, capsys):
    run = tmp_path / "smoke"
    train_cli(conf_dir, f"hydra.run.dir={run}")
    before = load_checkpoint(run)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        train_cli(conf_dir, "seed=5", f"hydra.run.dir={run}")
    err = error_lines(capsys)
    assert exc.value.code == 2 and len(err) == 1, err
    assert str(run) in err[0] and f"resume={run}" in err[0] and "overwrite=true" in err[0], err
    after = load_checkpoint(run)
    assert after["config"]["seed"] == before["config"]["seed"] == 0 and after["frames"] == before["frames"]
    assert (run / "checkpoints" / "last.pt").is_file() and (run / "metrics.csv").is_file()
    # overwrite=true: a new run in that dir, with no event files of the old one left in tb/
    old_events = set((run / "tb").iterdir())
    train_cli(conf_dir, "seed=5", "overwrite=true", f"hydra.run.dir={run}")
    assert load_checkpoint(run)["config"]["seed"] == 5
    assert not old_events & set((run / "tb").iterdir())
    # resume= is the other way out; evaluation keeps writing into existing run dirs
    T.main(["--config-dir", str(conf_dir), f"resume={run}", "ppo.total_steps=80"])
    assert load_checkpoint(run)["frames"] == 80
    E.main(["--config-dir", str(conf_dir), f"checkpoint={run / 'checkpoints' / 'last.pt'}", "+scenario=training",
            "sim=ci", "device=cpu", "task.horizon=10", "episodes=2", f"env_factory={FACTORY}", f"hydra.run.dir={run}"])
    assert (run / "eval.json").is_file()


def test_failed_commands_and_resumes_leave_no_empty_run_dir(conf_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # Hydra's default run dir: outputs/<date>/<time> under the cwd
    for bad in (["ppo.lr=-1"], ["sim.num_envs=0"], ["init_from=nowhere/last.pt"]):
        with pytest.raises(SystemExit) as exc:
            train_cli(conf_dir, *bad)
        assert exc.value.code == 2
    with pytest.raises(SystemExit):
        E.main(["--config-dir", str(conf_dir), "checkpoint=nowhere/last.pt", "sim=ci", "device=cpu"])
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("*")), \
        sorted((tmp_path / "outputs").rglob("*"))
    # a resumed run writes into its own dir: Hydra's new dir is folded into it (its log appended), then removed
    run = tmp_path / "run"
    train_cli(conf_dir, f"hydra.run.dir={run}")
    T.main(["--config-dir", str(conf_dir), f"resume={run}", "ppo.total_steps=80"])
    assert load_checkpoint(run)["frames"] == 80
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("*"))
    assert (run / "train.log").read_text().count("rockrl.train: run dir") == 2
    # a failure in an existing run dir keeps everything in it
    with pytest.raises(SystemExit):
        train_cli(conf_dir, "ppo.lr=-1", f"hydra.run.dir={run}")
    assert (run / "checkpoints" / "last.pt").is_file() and (run / ".hydra").is_dir()


def test_log_holds_what_the_console_showed(conf_dir, tmp_path, capsys):
    run = tmp_path / "run"
    train_cli(conf_dir, f"hydra.run.dir={run}")
    err = capsys.readouterr().err
    log = (run / "train.log").read_text()
    for line in ("rockrl.train: run dir", "done: 40 frames", "wrote "):
        assert line in err and line in log, line
    assert str(run / "checkpoints" / "last.pt") in log and str(run / "metrics.csv") in log
    out = tmp_path / "eval"
    E.main(["--config-dir", str(conf_dir), f"checkpoint={run}/checkpoints/last.pt", "+scenario=training", "sim=ci",
            "device=cpu", "task.horizon=10", "episodes=3", f"env_factory={FACTORY}", f"hydra.run.dir={out}"])
    console = capsys.readouterr()
    log = (out / "evaluate.log").read_text()
    assert "success rate [95 % CI]" in console.out and "success rate [95 % CI]" in log
    # 3 episodes on 2 envs: 4 run (2 per env), and it says so; every written file is named
    assert "episodes=3 runs 4 episodes" in console.err and "episodes=3 runs 4 episodes" in log
    assert str(out / "eval.json") in console.err and str(out / "episode_training.png") in console.err
    assert json.loads((out / "eval.json").read_text())["scenarios"]["training"]["episodes"] == 4


def test_json_is_strict_null_for_no_value(tmp_path):
    import numpy as np

    data = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": (np.float32(2.5), np.float64("nan")),
            "d": {"e": np.array([1.0, np.nan])}, "f": "NaN", "g": 3}
    assert strict(data) == {"a": None, "b": [1.0, None, None], "c": [2.5, None], "d": {"e": [1.0, None]},
                            "f": "NaN", "g": 3}
    text = dumps(data)
    assert "NaN" not in text.replace('"NaN"', "") and "Infinity" not in text
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict constant {c}"))
    path = write_json(tmp_path / "x.json", {"time_to_goal_mean": math.nan})
    assert json.loads(path.read_text()) == {"time_to_goal_mean": None}


def test_eval_json_is_strict_when_nothing_succeeded(conf_dir, tmp_path):
    """The stand-in's random start with a 1-step horizon: no episode reaches the goal, so time to goal has no value."""
    run = tmp_path / "run"
    train_cli(conf_dir, f"hydra.run.dir={run}")
    out = tmp_path / "eval"
    E.main(["--config-dir", str(conf_dir), f"checkpoint={run}/checkpoints/last.pt", "+scenario=training", "sim=ci",
            "device=cpu", "task.horizon=1", "task.delta_prox=0.0001", "episodes=2", f"env_factory={FACTORY}",
            f"hydra.run.dir={out}"])
    text = (out / "eval.json").read_text()
    report = json.loads(text, parse_constant=lambda c: pytest.fail(f"eval.json holds {c}"))
    s = report["scenarios"]["training"]
    assert s["success_rate"] == 0.0 and s["time_to_goal_mean"] is None


def test_first_kernel_compile_is_announced(monkeypatch, tmp_path, capsys):
    import warp as wp

    import rockrl.sim.world  # noqa: F401 - the modules whose kernels a World launches
    from rockrl.sim import warp_utils as U

    U.init_warp()
    monkeypatch.setattr(U, "_compile_noticed", False)
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path / "empty_cache"))
    assert U.compile_notice("cpu") is True and U.compile_notice("cpu") is False  # once per process
    assert "compiling simulation kernels for cpu on first use" in capsys.readouterr().err
    monkeypatch.undo()
    monkeypatch.setattr(U, "_compile_noticed", False)
    monkeypatch.setattr(U, "_module_cached", lambda name, device: True)
    assert U.compile_notice("cpu") is False  # everything cached: silent
