"""rockrl.bench: the world sweep's JSON keys and its argument errors (CPU, sim=ci; speed is judged on GPU)."""

import json

import pytest

from rockrl import bench


def test_world_bench_writes_every_key_per_num_envs(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["part=world", "device=cpu", "num_envs=1,2", "sim=ci", "steps=2", "repeats=1",
                       f"out={out}"]) == 0
    rep = json.loads(out.read_text())
    assert rep["device"] == "cpu" and "commit" in rep
    assert [r["num_envs"] for r in rep["runs"]] == [1, 2]
    for r in rep["runs"]:
        for key in ("env_steps_per_s", "train_steps_per_s", "particle_updates_per_s", "naive_ratio"):
            assert r[key] > 0, key
        assert r["gpu_mem_gb"] is None and r["kernel_profile"] == {}  # CUDA-only figures
        assert r["unhealthy_envs"] == 0 and r["fault_envs"]["any"] == 0 and "rock_through_bucket" in r["fault_envs"]
        # particle updates = env steps x particles x substeps
        assert abs(r["particle_updates_per_s"] / (r["env_steps_per_s"] * r["particles_per_env"] * r["substeps"]) - 1) < 1e-9
    assert "train-steps/s" in capsys.readouterr().out


def test_bench_rejects_unknown_keys_and_parts(capsys):
    assert bench.main(["part=world", "num_env=4"]) == 2
    assert bench.main(["part=fluid"]) == 2
    assert bench.main(["world"]) == 2  # not key=value: one line, no traceback
    err = capsys.readouterr().err
    assert "unknown key(s) ['num_env']" in err and "part must be soil or world" in err
    assert "arguments are key=value" in err and len(err.strip().splitlines()) == 3, err
    assert bench.main(["--help"]) == 0 and "part=world" in capsys.readouterr().out


def test_train_figure_from_trained_weights_and_bad_bench_values_are_one_line_errors(tmp_path, capsys):
    from rockrl.evaluate import SHIPPED_POLICY

    out = tmp_path / "bench.json"
    assert bench.main(["part=world", "device=cpu", "num_envs=2", "sim=ci", "steps=1", "repeats=1", "naive=0",
                       "profile=1", "train_iters=3", f"policy={SHIPPED_POLICY}", "policy_steps=2", f"out={out}"]) == 0
    (row,) = json.loads(out.read_text())["runs"]
    assert row["train_steps_per_s"] > 0 and row["train_iterations"] == 3 and row["train_policy"] == str(SHIPPED_POLICY)
    assert row["policy_env_steps_per_s"] > 0 and row["policy_steps"] == 2
    assert row["policy_list_builds_per_grain_step"] >= 0.0, row
    assert 0.0 < row["policy_host_ms_per_step"] < 1e3, row  # the env's own work, the world skipped
    assert row["policy_run_kernel_profile"] == {}, row  # CUDA activity timing only (its eager steps ran)
    assert 0.3 < row["policy_asleep_share"] <= 1.0, row  # sleep is the default: the settled bank beds fall asleep
    capsys.readouterr()
    for bad, key in (("steps=ten", "steps"), ("train_iters=1", "train_iters"), ("num_envs=2,x", "num_envs"),
                     ("policy=nowhere.pt", "policy"), ("policy_steps=many", "policy_steps")):
        assert bench.main(["part=world", "device=cpu", "sim=ci", "naive=0", "profile=0", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and key in err[0], err


def test_kernel_profile_steps_the_world_eagerly_and_puts_its_step_back():
    class World:  # records which step ran: the graph replay (``step``) or the eager one
        device = "cpu"

        def __init__(self):
            self.ran = []

        def step(self):
            self.ran.append("graph")

        def _control_step(self):
            self.ran.append("eager")

    w = World()
    assert bench.kernel_profile(w) == {} and w.ran == ["eager"]  # no CUDA activity timing on CPU
    assert bench.kernel_profile(w, lambda: w.step(), steps=3) == {} and w.ran == ["eager"] * 4
    w.step()
    assert w.ran[-1] == "graph"

    def failing_run():
        w.step()
        raise RuntimeError("a step failed")

    with pytest.raises(RuntimeError, match="a step failed"):
        bench.kernel_profile(w, failing_run)
    w.step()
    assert w.ran[-2:] == ["eager", "graph"]  # the world's own step again after the failure
