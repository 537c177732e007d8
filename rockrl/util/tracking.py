"""Experiment trackers beside metrics.csv and TensorBoard: Weights & Biases and MLflow, through TorchRL's logger
classes (``torchrl.record.loggers.get_logger``), switched on by ``logger.trackers``.

    python -m rockrl.train 'logger.trackers=[wandb]' logger.wandb.project=my_site
    python -m rockrl.train 'logger.trackers=[mlflow]' logger.mlflow.tracking_uri=http://host:5000
    python -m rockrl.evaluate checkpoint=... 'logger.trackers=[wandb]' video=true   # the scenario table and videos

metrics.csv (resumable, read by the plots) and TensorBoard stay the run's own record; a tracker gets the same rows
(finite numbers, step = env steps), the composed config as hyperparameters, and from ``rockrl.evaluate`` each
scenario's figures and, with ``video=true``, its video. The packages are optional (``pip install wandb`` /
``pip install mlflow``; the ``tracking`` extra has both). A resumed W&B run continues the same W&B run (its id is
saved in the checkpoint); MLflow starts a new run on resume (TorchRL cannot resume one).
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path
from typing import Any, Mapping

from rockrl.util.errors import require

TRACKERS = ("wandb", "mlflow")  # logger.trackers entries -> torchrl.record.loggers get_logger types
_PACKAGES = {"wandb": "wandb", "mlflow": "mlflow"}


def tracker_names(log_cfg) -> list[str]:
    """The ``logger.trackers`` list, checked: known names, each once, its package importable, MLflow's store named.
    (rockrl.config.validate calls it, so a bad setting stops before anything is built.)"""
    names = [str(n) for n in log_cfg.trackers]
    for n in names:
        require(n in TRACKERS, "logger.trackers", f"unknown tracker (one of {', '.join(TRACKERS)})", n)
        require(importlib.util.find_spec(_PACKAGES[n]) is not None, "logger.trackers",
                f"{n} is not installed (pip install {_PACKAGES[n]}, or the rockrl[tracking] extra)", n)
    require(len(set(names)) == len(names), "logger.trackers", "names a tracker twice", names)
    if "mlflow" in names:
        uri = log_cfg.mlflow.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
        require(bool(uri), "logger.mlflow.tracking_uri", "is needed for the mlflow tracker (a server, "
                "http://host:5000, or a database, sqlite:///path/mlflow.db; or set MLFLOW_TRACKING_URI)", uri)
    return names


class Trackers:
    """The trackers of one run (possibly none: every method is then a no-op).

    ``run_dir``: where W&B keeps its local files; ``name``: the run's name in the
    tracker; ``state``: :meth:`state_dict` of a resumed run's checkpoint; ``enabled`` False (a rank other than 0):
    none."""

    def __init__(self, log_cfg, run_dir: str | Path, name: str, state: Mapping[str, Any] | None = None,
                 enabled: bool = True):
        from torchrl.record.loggers import get_logger

        self.loggers: dict[str, Any] = {}
        self._closed_state: dict[str, Any] = {}
        run_dir = Path(run_dir)
        for n in tracker_names(log_cfg) if enabled else ():
            opts = log_cfg[n]
            saved = (state or {}).get(n)
            if n == "wandb":
                offline = bool(opts.offline)
                kw = {"wandb_kwargs": {"project": opts.project, "entity": opts.entity,
                                       "offline": offline}}
                # an offline run cannot be resumed (W&B resumes on its server): a resumed offline run starts anew
                self.loggers[n] = get_logger("wandb", str(run_dir), name, state_dict=None if offline else saved, **kw)
            else:  # mlflow: a local store in the run dir unless a tracking server is named
                from torchrl.record.loggers.mlflow import MLFlowLogger

                uri = opts.tracking_uri or os.environ["MLFLOW_TRACKING_URI"]  # (tracker_names checked it)
                self.loggers[n] = MLFlowLogger(exp_name=name, tracking_uri=str(uri))

    def __bool__(self) -> bool:
        return bool(self.loggers)

    def log_config(self, config: Mapping[str, Any]) -> None:
        """The run's composed config as hyperparameters (flattened ``a.b.c`` keys)."""
        flat = _flatten(config)
        for lg in self.loggers.values():
            lg.log_hparams(flat)

    def log_row(self, row: Mapping[str, Any], step: int, prefix: str = "train") -> None:
        """One metrics row (its finite numbers) at ``step`` (env steps), as ``prefix/<column>``."""
        metrics = {f"{prefix}/{k}": float(v) for k, v in row.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}
        for lg in self.loggers.values():
            lg.log_metrics(metrics, step=int(step))

    def log_video(self, name: str, frames, fps: int, step: int = 0) -> None:
        """A video: ``frames`` uint8 [T, H, W, 3] (numpy or torch)."""
        import torch

        video = torch.as_tensor(frames).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W], TorchRL's layout
        for lg in self.loggers.values():
            lg.log_video(name, video, step=int(step), fps=int(fps))

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps to resume the trackers (W&B: its run; MLflow cannot resume)."""
        if not self.loggers:
            return self._closed_state
        return {n: lg.state_dict() for n, lg in self.loggers.items() if n == "wandb"}

    def close(self) -> None:
        """Finish the trackers' runs (their state stays readable: the last checkpoint is written after this)."""
        self._closed_state = self.state_dict()
        for n, lg in self.loggers.items():
            if n == "wandb":
                lg.experiment.finish()
            elif n == "mlflow":
                import mlflow

                mlflow.end_run()
        self.loggers = {}


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v if isinstance(v, (int, float, str, bool)) or v is None else str(v)
    return out
