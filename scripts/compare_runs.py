"""Several training runs on one figure: each run's training-window success (smoothed) and validation success
against env steps and wall clock (rockrl.viz.plots.plot_runs), for seeds or an ablation.

    python scripts/compare_runs.py "run C=outputs/c/metrics.csv" "run D=outputs/d/metrics.csv" out=compare.png

Each argument but ``out=`` is ``LABEL=PATH`` (split at the last "=") (a run directory or its metrics.csv); ``out`` defaults to runs.png.
"""

from __future__ import annotations

import sys
from pathlib import Path

from rockrl.config import user_errors_exit
from rockrl.util.errors import ConfigError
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


def main(argv: list[str] | None = None) -> int:
    with user_errors_exit(discard_run_dir=False):
        runs, out = parse(sys.argv[1:] if argv is None else argv)
        print(plot_runs(runs, out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
