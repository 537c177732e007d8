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


def test_validation_stability_judges_the_readings_after_the_first_high_one():
    from rockrl.util.stats import validation_stability

    s = validation_stability([60, 120, 180, 240], [0.3, 0.86, 0.82, 0.9])
    assert (s["best"], s["best_wall_s"], s["first_high_wall_s"]) == (0.9, 240.0, 120.0)
    assert (s["lowest_after_high"], s["stable"]) == (0.82, True)
    assert validation_stability([60, 120, 180], [0.86, 0.79, 0.95])["stable"] is False  # one dip below 0.80
    assert validation_stability([60, 120], [0.5, 0.84])["stable"] is None  # never reached 0.85
    assert validation_stability([60, 120], [0.5, 0.9])["stable"] is None  # nothing after it to judge


def test_compare_runs_prints_each_runs_validation_line(tmp_path, capsys):
    path = tmp_path / "m.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "frames", "wall_s", "success_rate", "val_success"])
        for i, val in enumerate(["", "0.5", "", "0.9", "0.78", ""]):
            w.writerow([i + 1, (i + 1) * 1000, (i + 1) * 60.0, 0.5, val])
    assert compare_runs.main([f"run={path}", f"none={write_metrics(tmp_path / 'n.csv', [0.1] * 4, 99)}",
                              f"out={tmp_path / 'c.png'}"]) == 0
    out = capsys.readouterr().out
    assert ("run: 3 validations, best 0.900 at 4.0 min; >= 0.85 first at 4.0 min, lowest after it 0.780: NOT stable"
            in out)
    assert "none: 1 validations, best 0.080" in out  # only row 0 has a validation (every 99th)


def test_runs_that_log_the_std_and_throws_get_a_second_row(tmp_path):
    """A run with action_std / action_std_p90 / rock_thrown_rate columns adds a row of those against env steps; a
    run without them keeps the one row."""
    from rockrl.viz.plots import plot_runs

    path = tmp_path / "g.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "frames", "wall_s", "success_rate", "val_success", "action_std", "action_std_p90",
                    "rock_thrown_rate"])
        for i in range(12):
            w.writerow([i + 1, (i + 1) * 1000, (i + 1) * 2.0, min(0.1 * i, 0.7), "", 1.0 - 0.05 * i, 1.2, 0.02 * i])
    plain = write_metrics(tmp_path / "a.csv", np.linspace(0.0, 0.9, 12))
    one = mpimg.imread(plot_runs({"a": plain}, tmp_path / "one.png"))
    two = mpimg.imread(plot_runs({"a": plain, "g": path}, tmp_path / "two.png"))
    assert two.shape[0] > 1.6 * one.shape[0] and two.shape[1] == one.shape[1]
    lower = two[two.shape[0] // 2 + 20:]  # the second row holds curves, not only axes
    assert np.unique(lower.reshape(-1, lower.shape[-1]), axis=0).shape[0] > 50


def test_the_std_after_a_throw_is_drawn_where_a_run_logs_it(tmp_path):
    from rockrl.viz.plots import plot_runs

    def run(name, after):
        path = tmp_path / f"{name}.csv"
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["iteration", "frames", "wall_s", "success_rate", "action_std", "action_std_p90",
                        "rock_thrown_rate", "action_std_after_throw"])
            for i in range(12):
                w.writerow([i + 1, (i + 1) * 1000, (i + 1) * 2.0, 0.05 * i, 0.5, 0.8, 0.02 * i,
                            2.0 + 0.1 * i if after else ""])
        return path

    without = mpimg.imread(plot_runs({"g": run("without", False)}, tmp_path / "without.png"))
    with_it = mpimg.imread(plot_runs({"g": run("with", True)}, tmp_path / "with.png"))
    assert without.shape == with_it.shape
    h, w = without.shape[:2]
    lower_left = (slice(h // 2, h), slice(0, w // 2))
    assert not np.array_equal(without[lower_left], with_it[lower_left])  # the dashed curve (and its y range)
    # an empty column draws nothing: the same figure as a run that never logged it
    plain = tmp_path / "plain.csv"
    with open(run("empty", False)) as f:
        rows = list(csv.reader(f))
    with open(plain, "w", newline="") as f:
        csv.writer(f).writerows([r[:-1] for r in rows])
    assert np.array_equal(without, mpimg.imread(plot_runs({"g": plain}, tmp_path / "plain.png")))


def _eval_json(path, checkpoint, success, ci, **extra):
    path.parent.mkdir(parents=True)
    summary = {"episodes": 256, "success_rate": success, "success_ci95": ci, "ever_success_rate": 1.0,
               "time_to_goal_mean": 3.63, "time_to_goal_std": 0.64, "return_paper_mean": 1148.1,
               "return_paper_std": 239.3, "return_paper_literal_mean": 573.3, "return_paper_literal_std": 329.1,
               "rock_thrown_rate": 0.04, "fault_episodes": {"any": 0}, **extra}
    path.write_text(__import__("json").dumps({"checkpoint": checkpoint, "scenarios": {"training": summary}}))


def test_run_directories_with_evaluations_give_a_table_row_per_checkpoint(tmp_path, capsys):
    run = tmp_path / "s1"
    run.mkdir()
    write_metrics(run / "metrics.csv", np.linspace(0.0, 0.9, 12))
    (run / ".hydra").mkdir()
    (run / ".hydra" / "overrides.yaml").write_text("- ppo=scratch\n- seed=1\n- device=cuda:0\n"
                                                   "- logger.validate_interval=20\n- ppo.lr_bounds=[1e-5,2e-3]\n")
    _eval_json(run / "eval_wall_600s" / "eval.json", "/tmp/runs/s1/checkpoints/wall_600s.pt", 0.98828, [0.966, 0.996])
    _eval_json(run / "eval_last" / "eval.json", "/tmp/runs/s1/checkpoints/last.pt", 0.9609, [0.9296, 0.9786])
    plain = write_metrics(tmp_path / "plain.csv", [0.1] * 4)  # no run directory: no rows, no error
    table = tmp_path / "t" / "seeds.md"
    assert compare_runs.main([f"seed 1={run}", f"p={plain}", f"out={tmp_path / 'c.png'}", f"table={table}"]) == 0
    lines = table.read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("| run | checkpoint |")  # header, rule, two checkpoints
    assert lines[2] == ("| seed 1 | `last.pt` | training | 256 | **0.96** [0.93, 0.98] | 1.00 | 3.63 ± 0.64 | "
                        "1148 ± 239 | 573 ± 329 | 0.04 | 0 | ppo=scratch seed=1 ppo.lr_bounds=[1e-5,2e-3] |")
    assert "`wall_600s.pt` | training | 256 | **0.99** [0.97, 1.00]" in lines[3]
    assert lines[2] in capsys.readouterr().out
    # nothing to tabulate, or an eval.json that is not one: one line
    for args, message in (([f"p={plain}", f"table={table}"], "no run directory holds an eval_*/eval.json"),
                          ([f"seed 1={run}"], "eval_bad/eval.json: not an eval.json of rockrl.evaluate")):
        if "eval_bad" in message:
            (run / "eval_bad").mkdir()
            (run / "eval_bad" / "eval.json").write_text('{"checkpoint": "x.pt"}')
        with pytest.raises(SystemExit) as exc:
            compare_runs.main([*args, f"out={tmp_path / 'c.png'}"])
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and message in err and "\n" not in err
