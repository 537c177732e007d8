"""Multi-process PPO (rockrl.learn.distributed) on CPU with gloo: 2 ranks, 1 env each.

The spawn path (``distributed=true``) trains; the torchrun path (``python -m torch.distributed.run``)
resumes the same run. Both ranks must end with bit-identical weights (the checkpoint stores every rank's
weight digest), rank 0 alone writes the run dir, and the frame counts are summed over the ranks.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rockrl.learn import distributed as D
from rockrl import train as T
from rockrl.util.checkpoint import load_checkpoint
from rockrl.config import compose, normalise_overrides
from rockrl.util.errors import ConfigError

try:
    from test_config import make_conf_copy
except ImportError:
    from tests.test_config import make_conf_copy

REPO = Path(__file__).resolve().parent.parent
FACTORY = "tests.test_train_pipeline:make_standin_env"
# per rank: 1 env x 20 steps = 20 frames; 2 ranks = 40 frames per iteration
SMALL = ["sim=ci", "device=cpu", "sim.num_envs=1", "task.horizon=10", "ppo.steps_per_env=20", "ppo.minibatch_size=10",
         "ppo.total_steps=120", "logger.progress_bar=false", "logger.checkpoint_interval=2", f"env_factory={FACTORY}"]


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def assert_ranks_in_sync(ck):
    digests = ck["rank_param_digests"]
    assert len(digests) == 2 and digests[0] == digests[1], digests
    assert digests[0] == D.parameter_digest(ck["policy"], ck["value"])  # and they are the saved weights


def test_two_ranks_train_in_sync_and_resume_under_torchrun(tmp_path):
    conf = make_conf_copy(tmp_path / "conf")
    run = tmp_path / "run"
    T.main(["--config-dir", str(conf), *SMALL, "distributed=true", "distributed.nproc=2", f"hydra.run.dir={run}"])
    ck = load_checkpoint(run)
    assert (ck["iteration"], ck["frames"], ck["world_size"]) == (3, 120, 2)
    assert_ranks_in_sync(ck)
    assert len(ck["rng_ranks"]) == 2 and not (ck["rng_ranks"][0]["torch"] == ck["rng_ranks"][1]["torch"]).all()
    rows = read_csv(run / "metrics.csv")
    assert [int(r["frames"]) for r in rows] == [40, 80, 120]  # env steps of both ranks
    assert int(rows[-1]["episodes"]) == 12  # 2 ranks x 60 steps / horizon 10: episodes gathered from both

    # resume with torchrun (one Hydra app per rank); rank 1 must not write a run dir of its own
    work = tmp_path / "cwd"
    work.mkdir()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port", str(D.free_port()),
           "-m", "rockrl.train", "--config-dir", str(conf), f"resume={run}", "ppo.total_steps=200",
           f"hydra.run.dir={tmp_path / 'other'}"]
    proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ck2 = load_checkpoint(run)
    assert (ck2["iteration"], ck2["frames"]) == (5, 200)
    assert_ranks_in_sync(ck2)
    assert ck2["rank_param_digests"][0] != ck["rank_param_digests"][0]  # it did train further
    assert [int(r["frames"]) for r in read_csv(run / "metrics.csv")] == [40, 80, 120, 160, 200]
    assert list(work.iterdir()) == [] and not (tmp_path / "other" / "metrics.csv").exists()
    assert proc.stderr.count("rockrl.train: run dir") == 1  # one logger


def test_distributed_config_errors_name_the_key(tmp_path):
    assert normalise_overrides(["distributed=true", "distributed.nproc=2"]) == ["distributed.enabled=true",
                                                                                 "distributed.nproc=2"]
    cfg = compose(["device=cpu", "distributed=true"])
    with pytest.raises(ConfigError, match="distributed.nproc: no CUDA device visible"):
        T.train(cfg, tmp_path / "run")
    for bad, key in (("distributed.nproc=0", "distributed.nproc"), ("distributed.backend=mpi", "distributed.backend")):
        with pytest.raises(ConfigError, match=key):
            compose([bad])
    with pytest.raises(ConfigError, match="device: with 2 ranks"):
        D.rank_device("cuda:3", 1, 2)
    assert D.rank_device("cpu", 1, 2) == "cpu" and D.rank_device("cuda:3", 0, 1) == "cuda:3"


def test_two_ranks_each_step_their_own_world(tmp_path):
    """The real RockCaptureEnv (sim=ci, 1 env per rank): each rank builds and steps its own Warp World."""
    run = tmp_path / "real"
    T.main(["sim=ci", "device=cpu", "sim.num_envs=1", "task.horizon=6", "ppo.steps_per_env=6", "ppo.minibatch_size=6",
            "ppo.total_steps=12", "logger.progress_bar=false", "logger.plots=false", "distributed=true",
            "distributed.nproc=2", f"hydra.run.dir={run}"])
    ck = load_checkpoint(run)
    assert (ck["iteration"], ck["frames"], ck["world_size"]) == (1, 12, 2)
    assert_ranks_in_sync(ck)
    row = read_csv(run / "metrics.csv")[-1]
    assert int(row["episodes"]) == 2  # one 6-step episode per rank, both counted


@pytest.mark.gpu
@pytest.mark.skipif(not __import__("torch").cuda.device_count() >= 2, reason="needs 2 CUDA devices")
def test_two_gpus_nccl_in_sync(tmp_path):
    run = tmp_path / "gpu"
    T.main(["sim=ci", "sim.num_envs=8", "task.horizon=16", "ppo.steps_per_env=16", "ppo.minibatch_size=64",
            "ppo.total_steps=512", "logger.progress_bar=false", "logger.plots=false", "distributed=true",
            "distributed.nproc=2", f"hydra.run.dir={run}"])
    ck = load_checkpoint(run)
    assert (ck["frames"], ck["world_size"]) == (512, 2) and ck["config"]["device"] == "cuda:0"
    assert_ranks_in_sync(ck)
