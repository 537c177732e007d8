"""Several training runs on one figure: each run's training-window success (smoothed) and validation success
against env steps and wall clock (rockrl.viz.plots.plot_runs), for seeds or an ablation.

    python scripts/compare_runs.py "run C=outputs/c/metrics.csv" "run D=outputs/d/metrics.csv" out=compare.png

Each argument but ``out=`` is ``LABEL=PATH`` (split at the last "=") (a run directory or its metrics.csv); ``out`` defaults to runs.png.
It also prints one line per run on its validations (``val_success``): the best and when, the first reading >= 0.85 and
the lowest after it, and whether the run is stable in that sense (once >= 0.85, never below 0.80 again). Where a run
directory holds evaluations (``eval_*/eval.json``, written by ``python -m rockrl.evaluate ... hydra.run.dir=<run>/eval_<name>``,
as dev/gpu_scratch.sh does), it then prints a markdown table with one row per evaluated checkpoint and scenario, the
table of a seed or ablation comparison: its episodes, success [95 % CI], rock at the goal at some step, time to goal,
returns (energy as power, paper literal), rock thrown, fault episodes, and the run's command-line overrides
(.hydra/overrides.yaml; logger, device and hydra keys left out). ``table=FILE.md`` also writes that table.

    python scripts/compare_runs.py "seed 0=outputs/s0" "seed 1=outputs/s1" out=seeds.png table=seeds.md
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from omegaconf import OmegaConf

from rockrl.config import user_errors_exit
from rockrl.util.errors import ConfigError
from rockrl.util.stats import validation_stability
from rockrl.viz.plots import plot_runs


def parse(argv: list[str]) -> tuple[dict[str, Path], Path, Path | None]:
    """``LABEL=PATH`` arguments (and ``out=PNG``, ``table=MD``) to ({label: metrics.csv}, png, md or None); a one-line
    error names a bad one."""
    runs, out, table = {}, Path("runs.png"), None
    for arg in argv:
        label, sep, value = arg.rpartition("=")  # a label may hold "=", a path rarely does
        if not sep or not label or not value:
            raise ConfigError(f"'{arg}': expected LABEL=PATH (or out=PNG, table=MD)")
        if label == "out":
            out = Path(value)
            continue
        if label == "table":
            table = Path(value)
            continue
        path = Path(value)
        if path.is_dir():
            path = path / "metrics.csv"
        if not path.is_file():
            raise ConfigError(f"{label}: no metrics file at {path}")
        runs[label] = path
    if not runs:
        raise ConfigError("no runs given (LABEL=PATH ...)")
    return runs, out, table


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


# keys of a run's command line that do not change what it learns
NOT_RECIPE = ("logger.", "device", "hydra.", "resume")


def run_overrides(run_dir: Path) -> str:
    """The run's command-line overrides (``.hydra/overrides.yaml``) that say what it trained, space-separated."""
    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return ""
    try:
        items = OmegaConf.to_container(OmegaConf.load(path)) or []
    except Exception as e:  # a YAML scanner or parser error of any kind
        raise ConfigError(f"{path}: not readable YAML ({e.__class__.__name__})") from None
    return " ".join(str(o) for o in items if not str(o).lstrip("+~").startswith(NOT_RECIPE))


def evaluation_rows(label: str, run_dir: Path) -> list[str]:
    """Markdown rows, one per scenario of each ``eval_*/eval.json`` under ``run_dir`` (module docstring)."""
    rows, overrides = [], None
    for path in sorted(run_dir.glob("eval_*/eval.json")):
        try:
            e = json.loads(path.read_text())
            checkpoint, scenarios = Path(str(e["checkpoint"])).name, e["scenarios"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ConfigError(f"{path}: not an eval.json of rockrl.evaluate ({err.__class__.__name__}: {err})") from None
        overrides = run_overrides(run_dir) if overrides is None else overrides  # read once per run
        for name, s in scenarios.items():
            lo, hi = s["success_ci95"]
            faults = s.get("fault_episodes", {}).get("any", "")
            rows.append(f"| {label} | `{checkpoint}` | {name} | {s['episodes']} | **{s['success_rate']:.2f}** "
                        f"[{lo:.2f}, {hi:.2f}] | {s.get('ever_success_rate', float('nan')):.2f} | "
                        f"{s['time_to_goal_mean']:.2f} ± {s['time_to_goal_std']:.2f} | "
                        f"{s['return_paper_mean']:.0f} ± {s['return_paper_std']:.0f} | "
                        f"{s['return_paper_literal_mean']:.0f} ± {s['return_paper_literal_std']:.0f} | "
                        f"{s['rock_thrown_rate']:.2f} | {faults} | {overrides} |")
    return rows


def evaluation_table(runs: dict[str, Path]) -> str:
    """The markdown table of every run's evaluated checkpoints; "" where none has any."""
    rows = [r for label, path in runs.items() for r in evaluation_rows(label, path.parent)]
    if not rows:
        return ""
    head = ("| run | checkpoint | scenario | episodes | success [95 % CI] | rock at the goal at some step | "
            "time to goal [s] | return, energy as power | return, paper literal | rock thrown | fault episodes | "
            "overrides |\n" + "|---" * 12 + "|")
    return "\n".join([head, *rows]) + "\n"


def main(argv: list[str] | None = None) -> int:
    with user_errors_exit(discard_run_dir=False):
        runs, out, table_path = parse(sys.argv[1:] if argv is None else argv)
        print(plot_runs(runs, out))
        for label, path in runs.items():
            print(validation_line(label, path))
        table = evaluation_table(runs)
        if table:
            print(table, end="")
        if table_path is not None:
            if not table:
                raise ConfigError(f"table={table_path}: no run directory holds an eval_*/eval.json")
            table_path.parent.mkdir(parents=True, exist_ok=True)
            table_path.write_text(table)
            print(f"wrote {table_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
