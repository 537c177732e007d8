"""rockrl.bench: the world sweep's JSON keys and its argument errors (CPU, sim=ci; speed is judged on GPU)."""

import json

import pytest

from rockrl import bench


def test_world_bench_writes_every_key_per_num_envs(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["part=world", "device=cpu", "num_envs=[1,2]", "sim=ci", "steps=2", "repeats=1",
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
    assert "error: num_env: unknown key" in err and "error: part: must be soil, world or soak" in err
    assert "key=value" in err and len(err.strip().splitlines()) == 3, err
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
    assert 0.0 <= row["policy_due_share"] <= 1.0 and 0.0 <= row["policy_lists_renewed_per_due_rebuild"] <= 1.0, row
    assert 0.0 < row["policy_host_ms_per_step"] < 1e3, row  # the env's own work, the world skipped
    assert row["policy_run_kernel_profile"] == {}, row  # CUDA activity timing only (its eager steps ran)
    assert 0.3 < row["policy_asleep_share"] <= 1.0, row  # sleep is the default: the settled bank beds fall asleep
    capsys.readouterr()
    for bad, key in (("steps=ten", "steps"), ("train_iters=1", "train_iters"), ("num_envs=[2,x]", "num_envs"), ("num_envs=2,4", "num_envs"),
                     ("policy=nowhere.pt", "policy"), ("policy_steps=many", "policy_steps")):
        assert bench.main(["part=world", "device=cpu", "sim=ci", "naive=0", "profile=0", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and key in err[0], err


def test_bench_reads_hydra_lists_and_forwards_other_overrides_to_the_world(monkeypatch, tmp_path):
    """'num_envs=[1,2]' reaches the world part as [1, 2]; group and dotted overrides that are not bench keys go to the
    world's config (sim= on its own); Hydra writes no run dir and leaves the working dir."""
    import os

    seen = {}

    def fake_bench_world(**kw):
        seen.update(kw)
        return []

    monkeypatch.setattr(bench, "bench_world", fake_bench_world)
    monkeypatch.chdir(tmp_path)
    assert bench.main(["part=world", "device=cpu", "num_envs=[1,2]", "sim=ci", "material=sand",
                       "sim.neighbor.skin=0.4", "steps=3", "train=false", "profile=0"]) == 0
    assert seen["num_envs_list"] == [1, 2] and seen["steps"] == 3 and seen["repeats"] == 3
    assert seen["train"] is False and seen["profile"] is False and seen["naive"] is True
    assert seen["overrides"] == ["sim=ci", "material=sand", "sim.neighbor.skin=0.4"]
    assert os.getcwd() == str(tmp_path) and list(tmp_path.iterdir()) == []  # no outputs/, no .hydra/
    assert bench.main(["part=world", "device=cpu", "num_envs=4"]) == 0 and seen["num_envs_list"] == [4]
    # a null takes the part's value in by_part (conf/bench.yaml), which an override changes and the world never sees
    assert bench.main(["part=world", "device=cpu", "by_part.world.steps=7", "by_part.world.num_envs=[3]"]) == 0
    assert (seen["steps"], seen["repeats"], seen["num_envs_list"], seen["overrides"]) == (7, 3, [3], ["sim=default"])
    assert bench.world_overrides(["+foo=1", "~bar", "seed=2", "hydra.verbose=true", "ppo=gpu"]) == ["+foo=1", "~bar",
                                                                                                   "ppo=gpu"]


def test_bench_soil_and_soak_take_one_env_count(capsys):
    for part in ("soil", "soak"):
        assert bench.main([f"part={part}", "device=cpu", "sim=ci", "num_envs=[1,2]"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: num_envs: part={part} takes one env count"), err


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
    # no CUDA activity timing on CPU; PROFILE_STEPS (5) eager steps by default
    assert bench.kernel_profile(w) == {} and w.ran == ["eager"] * bench.PROFILE_STEPS == ["eager"] * 5
    assert bench.kernel_profile(w, lambda: w.step(), steps=3) == {} and w.ran == ["eager"] * 8
    w.step()
    assert w.ran[-1] == "graph"

    def failing_run():
        w.step()
        raise RuntimeError("a step failed")

    with pytest.raises(RuntimeError, match="a step failed"):
        bench.kernel_profile(w, failing_run)
    w.step()
    assert w.ran[-2:] == ["eager", "graph"]  # the world's own step again after the failure


def test_soak_runs_every_driver_at_sim_ci_and_writes_its_keys(tmp_path, capsys):
    out = tmp_path / "soak.json"
    assert bench.main(["part=soak", "device=cpu", "sim=ci", "num_envs=2", "env_steps=8", "seed=3", f"out={out}"]) == 0
    rep = json.loads(out.read_text())
    assert rep["device"] == "cpu" and "commit" in rep and rep["num_envs"] == 2 and rep["steps"] == 4
    assert rep["max_speed_bar"] == 6.0 and set(rep["fault_kinds"]) >= {"rock_through_bucket", "rock_below_bed"}
    assert [r["driver"] for r in rep["drivers"]] == ["uniform", "bang_bang", "policy"]
    for r in rep["drivers"]:
        assert r["env_steps"] == 8 and r["episodes"] == 2  # none ended in 4 steps: the two running ones
        assert set(r["fault_episodes"]) == set(rep["fault_kinds"]) | {"any"}
        assert r["clean"] and r["fault_episodes"]["any"] == 0, r
        for key in ("grains_put_back", "list_overflows", "skin_violations"):
            assert r[key] == 0, key
        assert set(r["max_overlap"]) == {"soil_soil", "soil_wall", "soil_bucket", "soil_rock", "rock_bucket",
                                         "rock_ground"}
        assert 0.0 < r["max_overlap"]["soil_soil"] < 0.5 and r["max_grain_speed"] > 0.0
        assert r["max_rock_speed"] > 0.5  # the rock falls from 0.5 m after the reset
        assert abs(r["rock_speed_ratio"] - r["max_rock_speed"] / 6.0) < 1e-9
        assert 0.0 < r["max_cylinder_load_ratio"] and r["rock_through_bucket"] is False and r["rock_below_bed"] is False
        # the per-env spread: quantiles ordered and at most the maximum, the argmax an env index
        for k, (p50, p99) in r["probe_env_quantiles"].items():
            top = r["max_overlap"].get(k[len("overlap_"):]) if k.startswith("overlap_") else None
            assert p50 <= p99 + 1e-6 and (top is None or p99 <= top + 1e-6), k
            assert r["probe_argmax_env"][k] in (0, 1)
        assert r["probe_env_quantiles"]["cylinder_load_ratio"][1] <= r["max_cylinder_load_ratio"] + 1e-6
    table = capsys.readouterr().out
    assert "bang_bang" in table and "max cylinder load / relief" in table and "rock through bucket" in table
    assert "cylinder load / relief, env p50/p99" in table


def test_probe_spread_names_the_env_of_the_maximum_and_its_quantiles():
    import torch

    from rockrl.sim.world import PROBE_KEYS

    per_env = torch.zeros(101, len(PROBE_KEYS))
    per_env[:, 0] = torch.arange(101, dtype=torch.float32)  # 0 .. 100: median 50, p99 99
    per_env[7, 1] = 96.0  # one env's outlier; every other env 0
    got = bench.probe_spread(per_env)
    assert got["quantiles"][PROBE_KEYS[0]] == pytest.approx([50.0, 99.0])
    assert got["argmax_env"][PROBE_KEYS[0]] == 100
    assert got["quantiles"][PROBE_KEYS[1]] == pytest.approx([0.0, 0.0]) and got["argmax_env"][PROBE_KEYS[1]] == 7


def test_soak_argument_errors_are_one_line(capsys):
    for bad, key in (("drivers=[uniform,wild]", "drivers"), ("drivers=uniform,bang_bang", "drivers"), ("switch_prob=2", "switch_prob"), ("steps=0", "steps")):
        assert bench.main(["part=soak", "device=cpu", "sim=ci", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and key in err[0], err
    assert bench.main(["part=soak", "device=cpu", "steps=2", "env_steps=4"]) == 2
    assert "not both" in capsys.readouterr().err


@pytest.mark.parametrize("std_mode", ["global", "state"])
def test_soak_policy_driver_samples_a_fresh_actor_at_std_one(std_mode):
    import torch
    from tensordict import TensorDict

    from rockrl.config import compose

    torch.manual_seed(0)
    ppo = compose(["device=cpu", f"ppo.std_mode={std_mode}", "ppo.log_std_init=-2.0"]).ppo  # std 0.14 unless reset
    drive = bench.soak_driver("policy", 4096, "cpu", torch.Generator().manual_seed(0), ppo_cfg=ppo)
    action = drive(TensorDict({"observation": torch.zeros(4096, 17)}, [4096]))
    assert action.shape == (4096, 3)
    assert 0.68 < float(action.std()) < 0.76  # N(~0, 1) clipped to [-1, 1]: std 0.72 (0.14 at log_std_init)


WARP_OOM = "Failed to allocate 15288238080 bytes on device 'cuda:0'"  # Warp's message, as an H100 gave it


def test_a_naive_bed_that_does_not_fit_skips_the_ratio_and_keeps_the_row(tmp_path, monkeypatch, capsys):
    def no_room(**_):
        raise RuntimeError(WARP_OOM)

    monkeypatch.setattr(bench, "bench_soil", no_room)
    out = tmp_path / "bench.json"
    assert bench.main(["part=world", "device=cpu", "num_envs=[1,2]", "sim=ci", "steps=1", "repeats=1", "train=0",
                       f"out={out}"]) == 0
    rows = json.loads(out.read_text())["runs"]
    assert [r["num_envs"] for r in rows] == [1, 2]  # the sweep went on past the first size
    for r in rows:
        assert r["env_steps_per_s"] > 0 and "naive_ratio" not in r
        assert "15.3 GB" in r["naive_skipped"] and "cuda:0" in r["naive_skipped"]
    assert "no naive ratio" in capsys.readouterr().out


def test_another_error_in_the_naive_bench_is_not_hidden(monkeypatch):
    def bug(**_):
        raise RuntimeError("index out of range")

    monkeypatch.setattr(bench, "bench_soil", bug)
    with pytest.raises(RuntimeError, match="index out of range"):
        bench.main(["part=world", "device=cpu", "num_envs=[1]", "sim=ci", "steps=1", "repeats=1", "train=0"])


def test_out_of_device_memory_is_one_line(monkeypatch, capsys):
    def no_room(*_, **__):
        raise RuntimeError(WARP_OOM)

    monkeypatch.setattr(bench, "bench_world", no_room)
    assert bench.main(["part=world", "device=cpu", "num_envs=[1]", "sim=ci"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error: out of device memory") and "15.3 GB" in err[0]
    assert "num_envs" in err[0]


def test_out_of_memory_is_told_from_other_runtime_errors():
    import torch

    from rockrl.util.errors import is_out_of_memory, out_of_memory_message

    assert is_out_of_memory(RuntimeError(WARP_OOM)) and is_out_of_memory(torch.OutOfMemoryError("CUDA out of memory"))
    assert not is_out_of_memory(RuntimeError("Failed to launch kernel")) and not is_out_of_memory(ValueError(WARP_OOM))
    assert out_of_memory_message(torch.OutOfMemoryError("CUDA out of memory.\nTried to allocate 2 GiB")).startswith(
        "out of device memory (CUDA out of memory.)")


def test_the_world_is_freed_before_the_naive_bed_is_built(monkeypatch):
    """At 16,384 envs the world's memory is what the naive reference's bed needs: no reference to the world (the
    timing closure included) may outlive its row."""
    import gc
    import weakref

    import rockrl.sim.world as world_module

    made = []

    class TrackedWorld(world_module.World):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(weakref.ref(self))

    alive_at_naive = []

    def naive_probe(**_):
        gc.collect()
        alive_at_naive.append(sum(ref() is not None for ref in made))
        raise RuntimeError(WARP_OOM)  # skip the ratio; the row is kept

    monkeypatch.setattr(world_module, "World", TrackedWorld)
    monkeypatch.setattr(bench, "bench_soil", naive_probe)
    assert bench.main(["part=world", "device=cpu", "num_envs=[1,2]", "sim=ci", "steps=1", "repeats=1",
                       "train=0"]) == 0
    assert len(made) == 2 and alive_at_naive == [0, 0]
