"""scripts/compare_runs.py and rockrl.viz.plots.plot_runs: several runs' metrics on one figure, bad arguments as
one-line errors."""

import csv

import matplotlib.image as mpimg
import numpy as np
import pytest

from scripts_loader import load_script

compare_runs = load_script("compare_runs")


def write_metrics(path, success, val_every=3):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "frames", "wall_s", "success_rate", "val_success"])
        for i, s in enumerate(success):
            val = f"{s * 0.8:g}" if i % val_every == 0 else ""
            w.writerow([i + 1, (i + 1) * 1000, (i + 1) * 2.0, "nan" if i == 0 else s, val])
    return path


def test_two_runs_plot(tmp_path, capsys):
    a = write_metrics(tmp_path / "a.csv", np.linspace(0.0, 0.9, 12))
    run_b = tmp_path / "run_b"
    run_b.mkdir()
    write_metrics(run_b / "metrics.csv", np.linspace(0.0, 0.4, 8))
    out = tmp_path / "figs" / "cmp.png"
    assert compare_runs.main([f"seed=0 (ppo=scratch)={a}", f"b={run_b}", f"out={out}"]) == 0
    image = mpimg.imread(out)
    assert image.shape[0] > 300 and image.shape[1] > 800
    # the curves are drawn: a blank figure would be one colour
    assert np.unique(image.reshape(-1, image.shape[-1]), axis=0).shape[0] > 50
    assert str(out) in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["nolabel"], "'nolabel': expected LABEL=PATH"),
    (["x=/no/such/metrics.csv"], "x: no metrics file at /no/such/metrics.csv"),
    (["out=a.png"], "no runs given"),
])
def test_bad_arguments_one_line(args, message, capsys):
    with pytest.raises(SystemExit) as exc:
        compare_runs.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
