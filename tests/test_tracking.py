"""logger.trackers: Weights & Biases (offline) and MLflow (a local file store) get a training run's rows and config and
an evaluation's figures, through TorchRL's loggers (rockrl.util.tracking); bad tracker settings are one-line errors.
Driven through the CLIs with the stand-in env of test_train_pipeline (CPU, seconds)."""

from __future__ import annotations

import csv
import json

import pytest

from rockrl import evaluate as E
from rockrl import train as T
from rockrl.util.checkpoint import load_checkpoint

try:  # tests/ is on sys.path under pytest
    from test_config import make_conf_copy
    from test_train_pipeline import FACTORY, SMALL
except ImportError:
    from tests.test_config import make_conf_copy
    from tests.test_train_pipeline import FACTORY, SMALL

wandb = pytest.importorskip("wandb")  # the test extra installs both
mlflow = pytest.importorskip("mlflow")


@pytest.fixture(scope="module")
def conf_dir(tmp_path_factory):
    return make_conf_copy(tmp_path_factory.mktemp("conf") / "conf")


@pytest.fixture
def mlflow_store(tmp_path, monkeypatch):
    """A local MLflow file store (MLflow >= 3 asks for an explicit opt-in to file stores)."""
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")
    return (tmp_path / "mlruns").as_uri()


def mlflow_runs(uri: str) -> list:
    """Every run of the store at ``uri`` (its .data.metrics / .data.params: the last value of each)."""
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    return client.search_runs([e.experiment_id for e in client.search_experiments()])


def test_training_rows_and_config_reach_mlflow_and_offline_wandb(conf_dir, tmp_path, mlflow_store, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    T.main(["--config-dir", str(conf_dir), *SMALL, "logger.trackers=[wandb,mlflow]",
            "logger.wandb.offline=true", f"logger.mlflow.tracking_uri={mlflow_store}", f"hydra.run.dir={run}"])
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    runs = mlflow_runs(mlflow_store)
    assert len(runs) == 1
    metrics, params = runs[0].data.metrics, runs[0].data.params
    # the last row's figures, at the same names the TensorBoard events use
    assert metrics["train/env_steps_per_s"] == pytest.approx(float(rows[-1]["env_steps_per_s"]), rel=1e-5)  # (metrics.csv keeps 6 digits)
    assert metrics["train/loss_critic"] == pytest.approx(float(rows[-1]["loss_critic"]), rel=1e-5)  # (metrics.csv keeps 6 digits)
    assert params["ppo.gamma"] == "0.99" and params["task.name"] == "paper"  # the composed config
    offline = list((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(offline) == 1 and offline[0].stat().st_size > 0
    state = load_checkpoint(run)["trackers"]
    assert set(state) == {"wandb"} and state["wandb"]["local"]["id"] in offline[0].name  # for a resume online


def test_evaluation_figures_reach_mlflow(conf_dir, tmp_path, mlflow_store):
    run = tmp_path / "run"
    T.main(["--config-dir", str(conf_dir), *SMALL, f"hydra.run.dir={run}"])
    out = tmp_path / "eval"
    E.main(["--config-dir", str(conf_dir), f"checkpoint={run / 'checkpoints' / 'last.pt'}", "+scenario=sand",
            "sim=ci", "device=cpu", "task.horizon=10", "episodes=4", f"env_factory={FACTORY}",
            "logger.trackers=[mlflow]", f"logger.mlflow.tracking_uri={mlflow_store}", f"hydra.run.dir={out}"])
    report = json.loads((out / "eval.json").read_text())
    metrics = mlflow_runs(mlflow_store)[0].data.metrics
    assert metrics["eval/sand/ppo/success_rate"] == report["scenarios"]["sand"]["success_rate"]
    assert metrics["eval/sand/ppo/episodes"] == 4


@pytest.mark.parametrize("extra, expected", [
    (["logger.trackers=[neptune]"], "error: logger.trackers: unknown tracker (one of wandb, mlflow), got 'neptune'"),
    (["logger.trackers=[mlflow]"], "error: logger.mlflow.tracking_uri: is needed for the mlflow tracker"),
])
def test_bad_tracker_settings_are_one_line_errors(conf_dir, tmp_path, capsys, monkeypatch, extra, expected):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(SystemExit) as exc:
        T.main(["--config-dir", str(conf_dir), *SMALL, *extra, f"hydra.run.dir={tmp_path / 'r'}"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith(expected), err
    assert not (tmp_path / "r").exists()  # refused before the run dir is made
