"""The paper's figures (matplotlib, Agg backend: works headless).

- ``plot_episode(trajectory, path)``: one successful episode in three panels, as the paper's
  figures: rock and bucket x-z trajectories with the goal square (side 2*delta_prox), joint speed
  commands vs time, cabin pitch/roll vs time with the +-delta_tilt band.
- ``plot_training_curves(csv_path, path)``: mean episode return and success rate vs env steps,
  smoothed as the paper (w_s = 0.9) over the faint raw values.
- ``plot_runs({label: csv_path}, path)``: several runs (seeds, ablations) on shared axes: the training
  window's success (smoothed) and the validation success against env steps and wall clock
  (``scripts/compare_runs.py``).

A trajectory is a dict of numpy arrays, T control steps:
  t (T,) s; rock_xz, bucket_xz (T, 2) m; goal_xz (2,) m; speed_command (T, 3) m/s (boom, arm,
  bucket); pitch, roll (T,) rad; delta_prox (m) and delta_tilt (rad) floats; optional title str.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rockrl.util.stats import ema_smooth  # noqa: E402

JOINTS = ("boom", "arm", "bucket")


def _save(fig, path: str | os.PathLike) -> Path:
    """Lay out ``fig``, write it to ``path`` (PNG, 110 dpi; parent folders made) and close it."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_episode(trajectory: dict, path: str | os.PathLike) -> Path:
    tr = {k: (np.asarray(v) if not isinstance(v, (str, float, int)) else v) for k, v in trajectory.items()}
    t = tr["t"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))

    ax = axes[0]
    ax.plot(tr["rock_xz"][:, 0], tr["rock_xz"][:, 1], label="rock CoM", color="tab:brown")
    ax.plot(tr["bucket_xz"][:, 0], tr["bucket_xz"][:, 1], label="bucket centre", color="tab:blue")
    ax.plot(*tr["rock_xz"][0], "o", color="tab:brown", ms=4)
    ax.plot(*tr["bucket_xz"][0], "o", color="tab:blue", ms=4)
    gx, gz = tr["goal_xz"]
    d = float(tr["delta_prox"])
    ax.add_patch(plt.Rectangle((gx - d, gz - d), 2 * d, 2 * d, fill=False, ec="green", lw=1.5,
                               label=f"goal +-{d:g} m"))
    ax.set_xlabel("x [m] (base frame, rear = +x)")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("trajectories in the x-z plane")

    ax = axes[1]
    for j, name in enumerate(JOINTS):
        ax.plot(t, tr["speed_command"][:, j], label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("speed command [m/s]")
    ax.legend(fontsize=8)
    ax.set_title("joint speed commands")

    ax = axes[2]
    ax.plot(t, tr["pitch"], label="pitch $\\theta$")
    ax.plot(t, tr["roll"], label="roll $\\phi$")
    b = float(tr["delta_tilt"])
    for s in (-b, b):
        ax.axhline(s, color="green", ls="--", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("angle [rad]")
    ax.legend(fontsize=8)
    ax.set_title("cabin tilt (band: $\\pm\\delta_{tilt}$)")

    if "title" in tr:
        fig.suptitle(str(tr["title"]))
    return _save(fig, path)


def read_metrics(csv_path: str | os.PathLike) -> dict[str, np.ndarray]:
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, list[float]] = {}
    for row in rows:
        for k, v in row.items():
            try:
                cols.setdefault(k, []).append(float(v))
            except (TypeError, ValueError):
                cols.setdefault(k, []).append(math.nan)
    return {k: np.asarray(v) for k, v in cols.items()}


def _plot_logged(ax, x: np.ndarray, y: np.ndarray | None, *fmt, smooth=None, **kwargs) -> None:
    """Plot column ``y`` of a metrics file against ``x`` at its finite entries (``smooth`` applied to them), if the
    run logged it (a column of the same length with a finite entry)."""
    if y is None or y.size != x.size or not np.isfinite(y).any():
        return
    ok = np.isfinite(y)
    ax.plot(x[ok], y[ok] if smooth is None else smooth(y[ok]), *fmt, **kwargs)


def plot_training_curves(csv_path: str | os.PathLike, path: str | os.PathLike, weight: float = 0.9) -> Path:
    """Mean episode return and success rate (raw and EMA-smoothed) against env steps (top row) and against
    the run's wall-clock time in minutes (bottom row), from a run's metrics.csv; with the validation columns
    (logger.validate_interval) also the deterministic policy's validation return and success."""
    m = read_metrics(csv_path)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    wall_min = m.get("wall_s", np.zeros(0)) / 60.0
    for row, (x, xlabel) in enumerate(((m.get("frames", np.zeros(0)), "env steps"), (wall_min, "wall-clock [min]"))):
        for ax, key, label in ((axes[row, 0], "return_mean", "mean episode return"),
                               (axes[row, 1], "success_rate", "success rate")):
            y = m.get(key, np.zeros(0))
            ax.plot(x, y, alpha=0.3, color="tab:blue")
            ax.plot(x, ema_smooth(y, weight), color="tab:blue", label=f"smoothed (w_s={weight:g})")
            # val_return / val_success (logger.validate_*)
            _plot_logged(ax, x, m.get("val_" + key.split("_")[0]), "o-", color="tab:orange", ms=3,
                         label="validation (deterministic)")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[row, 1].set_ylim(-0.02, 1.02)
    return _save(fig, path)


def plot_runs(runs: dict[str, str | os.PathLike], path: str | os.PathLike, weight: float = 0.9) -> Path:
    """Several runs' metrics.csv on shared axes, one colour per run: the training window's success rate (the
    policy sampling; EMA-smoothed, w_s = ``weight``) as a line and the validation success (the deterministic
    policy, logger.validate_interval) as dots joined by a dashed line, against env steps (left) and wall-clock
    minutes (right). A run without validation columns shows its training success only. Where a run logs them, a
    second row against env steps: the std the policy samples with (``action_std``, ``action_std_p90`` dotted and
    ``action_std_after_throw``, the states after the episode's throw, dashed)
    and the share of training episodes with the rock thrown (``rock_thrown_rate``, smoothed): what a run that
    finds the goal and then loses it does meanwhile (RESULTS.md, run G)."""
    if not runs:
        raise ValueError("plot_runs: no runs given")
    metrics = {label: read_metrics(csv_path) for label, csv_path in runs.items()}
    lower = any(np.isfinite(m.get(k, np.zeros(0))).any() for m in metrics.values()
                for k in ("action_std", "rock_thrown_rate"))
    fig, grid = plt.subplots(2 if lower else 1, 2, figsize=(12, 8.5 if lower else 4.5), squeeze=False)
    axes = grid[0]
    axes[1].sharey(axes[0])
    for i, (label, m) in enumerate(metrics.items()):
        colour = f"C{i % 10}"
        for ax, x in ((axes[0], m.get("frames", np.zeros(0))), (axes[1], m.get("wall_s", np.zeros(0)) / 60.0)):
            # (the training success is nan before the first episodes end)
            _plot_logged(ax, x, m.get("success_rate"), color=colour, label=f"{label}: training (sampled)",
                         smooth=lambda y: ema_smooth(y, weight))
            _plot_logged(ax, x, m.get("val_success"), "o--", color=colour, ms=3, lw=1,
                         label=f"{label}: validation (mean)")
        if lower:
            x = m.get("frames", np.zeros(0))
            for key, style, name in (("action_std", "-", "mean"), ("action_std_p90", ":", "90th percentile"),
                                     ("action_std_after_throw", "--", "after a throw")):
                _plot_logged(grid[1, 0], x, m.get(key), style, color=colour, label=f"{label}: {name}")
            _plot_logged(grid[1, 1], x, m.get("rock_thrown_rate"), color=colour, label=label,
                         smooth=lambda y: ema_smooth(y, weight))
    for ax, xlabel in zip(axes, ("env steps", "wall-clock [min]")):
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].legend(fontsize=7, loc="upper left")
    if lower:
        for ax, ylabel in ((grid[1, 0], "std sampled with"), (grid[1, 1], "rock thrown (training episodes)")):
            ax.set_xlabel("env steps")
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=7)
    return _save(fig, path)
