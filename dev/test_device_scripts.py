"""The GPU host's scripts (dev/device_*.sh) run only on that host: check here, on any machine, that they parse and
that device_call.sh refuses an unknown plan before it installs anything. ``python -m pytest dev``"""

import subprocess
from pathlib import Path

import pytest

SCRIPTS = sorted(Path(__file__).resolve().parent.glob("*.sh"))


@pytest.mark.parametrize("script", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_script_parses(script):
    r = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_device_call_refuses_an_unknown_plan_before_installing(tmp_path):
    script = next(p for p in SCRIPTS if p.name == "device_call.sh")
    r = subprocess.run(["bash", str(script), "fine-tune"], capture_output=True, text=True, cwd=tmp_path,
                       env={"OUT": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 2 and "unknown plan 'fine-tune'" in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert not (tmp_path / "install.log").exists()  # nothing installed


def _sweep(tmp_path, runs: str, gpus: int, **env):
    """dev/gpu_sweep.sh with a stand-in nvidia-smi listing ``gpus`` GPUs and a stand-in per-run script that records
    what it was given."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    smi = bin_dir / "nvidia-smi"
    smi.write_text("#!/bin/sh\n" + "".join(f"echo 'GPU {i}: NVIDIA H100 (UUID: GPU-{i})'\n" for i in range(gpus)))
    smi.chmod(0o755)
    stub = tmp_path / "stub.sh"
    stub.write_text('echo "gpu=$CUDA_VISIBLE_DEVICES seed=$SEED run=$RUN pre=$PRE extra=$TRAIN_EXTRA train_s=$TRAIN_S"'
                    ' > $OUT/times.txt\n')
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    script = next(p for p in SCRIPTS if p.name == "gpu_sweep.sh")
    return subprocess.run(["bash", str(script)], capture_output=True, text=True, cwd=tmp_path,
                          env={"OUT": str(out), "PATH": f"{bin_dir}:/usr/bin:/bin", "RUNS": runs,
                               "SCRATCH": str(stub), **env}), out


def test_gpu_sweep_gives_each_run_its_own_gpu_seed_outputs_and_overrides(tmp_path):
    runs = "# seeds, then an ablation\ns0 0\n\ns1 1\nno_bounds 0 ppo.bounds_loss_coef=0 task.shaping.enabled=false\n"
    r, out = _sweep(tmp_path, runs, gpus=4, PRE="tests", TRAIN_S="690")
    assert r.returncode == 0, r.stdout + r.stderr
    got = {name: (out / name / "times.txt").read_text().strip() for name in ("s0", "s1", "no_bounds")}
    assert got["s0"] == "gpu=0 seed=0 run=/tmp/runs/s0 pre=tests extra= train_s=690"
    assert got["s1"] == "gpu=1 seed=1 run=/tmp/runs/s1 pre= extra= train_s=690"  # the GPU tests run once
    assert got["no_bounds"] == ("gpu=2 seed=0 run=/tmp/runs/no_bounds pre= "
                                "extra=ppo.bounds_loss_coef=0 task.shaping.enabled=false train_s=690")
    assert "== no_bounds" in r.stdout and got["s1"] in r.stdout


@pytest.mark.parametrize("runs,gpus,message", [
    ("a 0\nb 1\nc 2", 2, "3 runs for 2 GPUs"), ("", 8, "RUNS is empty"), ("a x", 8, "run 'a' needs a seed"),
    ("a 0\na 1", 8, "run name 'a' given twice"), ("a/b 0", 8, "bad run name 'a/b'")])
def test_gpu_sweep_refuses_a_bad_plan_before_starting_anything(tmp_path, runs, gpus, message):
    r, out = _sweep(tmp_path, runs, gpus=gpus)
    assert r.returncode == 2 and message in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert not any(out.iterdir())  # no run started


def test_gpu_soak_starts_once_and_a_later_invocation_waits_and_collects(tmp_path):
    """dev/gpu_soak.sh with stand-ins for nvidia-smi and python3 (which records its arguments and writes the JSON):
    the first invocation starts the soak detached and waits for it; a second one starts nothing and copies the
    results again."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "nvidia-smi").write_text("#!/bin/sh\necho 'NVIDIA H100 80GB HBM3'\n")
    (bin_dir / "python3").write_text('#!/bin/sh\necho "$@" >> ' + str(tmp_path / "calls") + '\n'
                                     'for a in "$@"; do case $a in out=*) echo "{}" > "${a#out=}" ;; esac; done\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    script = next(p for p in SCRIPTS if p.name == "gpu_soak.sh")
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "SOAK_DIR": str(tmp_path / "soak"), "DRIVERS": "bang_bang policy",
           "ENV_STEPS": "1000", "WAIT_S": "20"}
    for k in (1, 2):
        out = tmp_path / f"out{k}"
        out.mkdir()
        r = subprocess.run(["bash", str(script)], capture_output=True, text=True, cwd=tmp_path,
                           env={**env, "OUT": str(out)})
        assert r.returncode == 0, r.stdout + r.stderr
        assert (out / "soak.json").read_text().strip() == "{}" and "soak ended" in r.stdout
    calls = (tmp_path / "calls").read_text().splitlines()
    assert calls == ["-m rockrl.bench part=soak device=cuda:0 num_envs=4096 drivers=[bang_bang,policy] env_steps=1000 "
                     f"out={tmp_path / 'soak' / 'soak.json'}"]  # started once
    bad = subprocess.run(["bash", str(script)], capture_output=True, text=True, cwd=tmp_path,
                         env={**env, "SOAK_DIR": str(tmp_path / "s2"), "DRIVERS": "x;rm", "OUT": str(tmp_path)})
    assert bad.returncode == 2 and "bad DRIVERS" in bad.stdout


def _queue(tmp_path, out_name: str, **env):
    """dev/gpu_queue.sh with a stand-in per-run script that records what it was given and when it ran."""
    stub = tmp_path / "stub.sh"
    stub.write_text('echo "seed=$SEED run=$RUN extra=$TRAIN_EXTRA train_s=$TRAIN_S detach=${DETACH:-} pre=${PRE:-}"'
                    ' > $OUT/times.txt\n'
                    f'echo "$SEED start" >> {tmp_path}/order; sleep 0.3; echo "$SEED end" >> {tmp_path}/order\n'
                    'echo tarball > $OUT/run.tar.gz\n')
    out = tmp_path / out_name
    out.mkdir()
    script = next(p for p in SCRIPTS if p.name == "gpu_queue.sh")
    return subprocess.run(["bash", str(script)], capture_output=True, text=True, cwd=tmp_path,
                          env={"OUT": str(out), "PATH": "/usr/bin:/bin", "QUEUE_DIR": str(tmp_path / "q"),
                               "SCRATCH": str(stub), **env}), out


def test_gpu_queue_runs_one_after_another_and_a_later_invocation_collects(tmp_path):
    runs = "# a seed, then an ablation\ns2_ent 2 ppo.entropy_coef=3e-4\n\ns0 0\n"
    r, out = _queue(tmp_path, "out1", RUNS=runs, TRAIN_S="625", DETACH="1", PRE="tests", WAIT_S="20")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "queue ended" in r.stdout
    assert (out / "s2_ent" / "times.txt").read_text().strip() == \
        "seed=2 run=/tmp/runs/s2_ent extra=ppo.entropy_coef=3e-4 train_s=625 detach= pre="
    assert (out / "s0" / "times.txt").read_text().strip() == "seed=0 run=/tmp/runs/s0 extra= train_s=625 detach= pre="
    assert (out / "s0" / "run.tar.gz").exists()
    assert (tmp_path / "order").read_text().split("\n")[:4] == ["2 start", "2 end", "0 start", "0 end"]  # in turn
    r2, out2 = _queue(tmp_path, "out2", RUNS="other 5", WAIT_S="5")  # started already: nothing new, copied again
    assert r2.returncode == 0 and (out2 / "s0" / "run.tar.gz").exists() and not (out2 / "other").exists()
    assert (tmp_path / "order").read_text().count("start") == 2


@pytest.mark.parametrize("runs,message", [("", "RUNS is empty"), ("a x", "run 'a' needs a seed"),
                                          ("a 0\na 1", "run name 'a' given twice")])
def test_gpu_queue_refuses_a_bad_plan_before_starting_anything(tmp_path, runs, message):
    r, out = _queue(tmp_path, "out", RUNS=runs, WAIT_S="5")
    assert r.returncode == 2 and message in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert not (tmp_path / "q").exists() and not any(out.iterdir())


PLANS = sorted((Path(__file__).resolve().parent / "plans").glob("*.runs"))


@pytest.mark.parametrize("plan", PLANS, ids=[p.name for p in PLANS])
def test_each_planned_run_composes_with_the_scratch_preset(plan):
    """Every line of a dev/plans/*.runs file is a run gpu_scratch.sh can start: its overrides compose and validate
    with ppo=scratch (rockrl.config.compose, the check rockrl.train makes), and each changes the composed config."""
    from rockrl.config import compose

    lines = [ln.split() for ln in plan.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines and len({ln[0] for ln in lines}) == len(lines)
    base = compose(["ppo=scratch"])
    for name, seed, *overrides in lines:
        assert seed.isdigit(), name
        if overrides:
            assert compose(["ppo=scratch", *overrides]) != base, f"{name}: {overrides} change nothing"


def test_gpu_queue_reads_its_plan_from_a_file(tmp_path):
    plan = tmp_path / "plan.runs"
    plan.write_text("# two runs\na 3 ppo.gamma=0.99\nb 4\n")
    r, out = _queue(tmp_path, "out", RUNS_FILE=str(plan), WAIT_S="20")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "a" / "times.txt").read_text().startswith("seed=3 run=/tmp/runs/a extra=ppo.gamma=0.99")
    missing, _ = _queue(tmp_path, "out2", RUNS_FILE=str(tmp_path / "none.runs"), QUEUE_DIR=str(tmp_path / "q2"))
    assert missing.returncode == 2 and "not found" in missing.stdout
