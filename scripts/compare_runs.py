"""Several training runs on one figure: each run's training-window success (smoothed) and validation success
against env steps and wall clock (rockrl.viz.plots.plot_runs), for seeds or an ablation.

    python scripts/compare_runs.py "run C=outputs/c/metrics.csv" "run D=outputs/d/metrics.csv" out=compare.png

Each argument but ``out=`` is ``LABEL=PATH`` (split at the last "=") (a run directory or its metrics.csv); ``out`` defaults to runs.png.
It also prints one line per run on its validations (``val_success``): the best and when, the first reading >= 0.85 and
the lowest after it, and whether the run is stable in that sense (once >= 0.85, never below 0.80 again).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

from rockrl.config import user_errors_exit
from rockrl.util.errors import ConfigError
from rockrl.util.stats import validation_stability
from rockrl.viz.plots import plot_runs


def parse(argv: list[str]) -> tuple[dict[str, Path], Path]:
    """``LABEL=PATH`` arguments (and ``out=PNG``) to ({label: metrics.csv}, png); a one-line error names a bad one."""
    runs, out = {}, Path("runs.png")
    for arg in argv:
        label, sep, value = arg.rpartition("=")  # a label may hold "=", a path rarely does
        if not sep or not label or not value:
            raise ConfigError(f"'{arg}': expected LABEL=PATH (or out=PNG)")
        if label == "out":
            out = Path(value)
            continue
        path = Path(value)
        if path.is_dir():
            path = path / "metrics.csv"
        if not path.is_file():
            raise ConfigError(f"{label}: no metrics file at {path}")
        runs[label] = path
    if not runs:
        raise ConfigError("no runs given (LABEL=PATH ...)")
    return runs, out


def validation_line(label: str, path: Path) -> str:
    """One line on a run's validations (module docstring)."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("val_success") not in (None, "", "nan")]
    if not rows:
        return f"{label}: no validations"
    s = validation_stability([float(r["wall_s"]) for r in rows], [float(r["val_success"]) for r in rows])
    minutes = lambda t: f"{t / 60:.1f} min"  # noqa: E731
    line = f"{label}: {s['validations']} validations, best {s['best']:.3f} at {minutes(s['best_wall_s'])}"
    if s["first_high_wall_s"] is None:
        return line + "; none reached 0.85"
    line += f"; >= 0.85 first at {minutes(s['first_high_wall_s'])}"
    if s["stable"] is None:
        return line + ", no validation after it: stability not tested"
    return (line + f", lowest after it {s['lowest_after_high']:.3f}: "
            + ("stable (none below 0.80 after)" if s["stable"] else "NOT stable (one below 0.80 after)"))


def main(argv: list[str] | None = None) -> int:
    with user_errors_exit(discard_run_dir=False):
        runs, out = parse(sys.argv[1:] if argv is None else argv)
        print(plot_runs(runs, out))
        for label, path in runs.items():
            print(validation_line(label, path))
    return 0


if __name__ == "__main__":
    sys.exit(main())
