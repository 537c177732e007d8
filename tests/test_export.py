"""rockrl.export: the ONNX controller equals the torch actor (normalisation, MLP mean, clip, m/s scale)."""

from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from rockrl import export as X
from rockrl.learn import ppo as P
from rockrl.util.checkpoint import rng_state, save_checkpoint
from rockrl.config import compose, to_container

ort = pytest.importorskip("onnxruntime")


def _checkpoint(path, overrides=()):
    cfg = compose(["device=cpu", *overrides])
    torch.manual_seed(3)
    actor = P.make_actor(17 * int(cfg.ppo.frame_stack), 3, cfg.ppo, "cpu")
    with torch.no_grad():  # a policy with large outputs, so that the clip to [-1, 1] is exercised
        for p in actor.parameters():
            p.mul_(0).add_(torch.randn_like(p))
    save_checkpoint(path, {"policy": actor.state_dict(), "value": {}, "optimizer": {}, "frames": 7, "iteration": 1, "rng": rng_state(),
                           "config": to_container(cfg), "obs_dim": 17 * int(cfg.ppo.frame_stack), "action_dim": 3})
    return cfg, actor


@pytest.mark.parametrize("std_mode", ["global", "state"])
def test_onnx_controller_matches_the_torch_actor_in_machine_units(tmp_path, std_mode):
    """The controller is the deterministic policy: with ppo.std_mode=state the MLP's first action_dim outputs (its
    log-std half is not exported)."""
    cfg, actor = _checkpoint(tmp_path / "ck.pt", [f"ppo.std_mode={std_mode}"])
    report = X.export_onnx(tmp_path / "ck.pt", tmp_path / "policy.onnx", samples=512)
    assert report["max_abs_action_diff"] <= 1e-4 and report["samples"] == 515
    # independent check on raw observations in SI units: normalise with the env's bounds by hand
    from rockrl.task.env import observation_bounds
    from rockrl.sim.excavator import ExcavatorParams

    lo, hi = observation_bounds(ExcavatorParams.from_cfg(cfg.machine))
    raw = X.sample_observations(lo, hi, 64, seed=1)
    norm = np.clip(2 * (raw - lo) / (hi - lo) - 1, -1, 1).astype(np.float32)
    with torch.no_grad():
        want = actor(TensorDict({"observation": torch.as_tensor(norm)}, [64]))["loc"].clamp(-1, 1).numpy()
    action, speed = ort.InferenceSession(str(tmp_path / "policy.onnx")).run(None, {"observation": raw})
    assert action.shape == (64, 3)
    np.testing.assert_allclose(action, want, atol=1e-4)
    np.testing.assert_allclose(speed, want * np.array(cfg.task.action_scale), atol=1e-4)
    assert (np.abs(action) == 1.0).any()  # the clip is in the graph


def test_export_cli_errors_are_one_line(tmp_path, capsys):
    assert X.main([f"checkpoint={tmp_path / 'missing.pt'}"]) == 2
    _checkpoint(tmp_path / "lstm.pt", ["ppo.policy=lstm"])
    assert X.main([f"checkpoint={tmp_path / 'lstm.pt'}", f"out={tmp_path / 'x.onnx'}"]) == 2
    assert X.main(["checkpoints=x"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert len(err) == 3
    assert "missing.pt: checkpoint not found" in err[0] and "ppo.policy" in err[1] and "unknown key" in err[2]


def test_export_cli_parses_hydra_overrides(tmp_path, monkeypatch, capsys):
    """conf/export.yaml's keys reach export_onnx (defaults: the shipped policy, outputs/export/<name>.onnx); bad values
    are one line; Hydra writes no run dir and leaves the working dir."""
    import os

    from rockrl.evaluate import SHIPPED_POLICY

    calls = []

    def fake_export(ckpt, out, samples, atol):
        calls.append((ckpt, out, samples, atol))
        return {"onnx": str(out), "samples": samples, "max_abs_action_diff": 0.0, "max_abs_speed_diff_m_s": 0.0}

    monkeypatch.setattr(X, "export_onnx", fake_export)
    monkeypatch.chdir(tmp_path)
    assert X.main([]) == 0
    assert calls[-1] == (Path(SHIPPED_POLICY), Path("outputs") / "export" / f"{Path(SHIPPED_POLICY).stem}.onnx", 4096, 1e-4)
    assert X.main(["checkpoint=a/b.pt", "out=c.onnx", "samples=8", "atol=0.01"]) == 0
    assert calls[-1] == (Path("a/b.pt"), Path("c.onnx"), 8, 0.01)
    assert os.getcwd() == str(tmp_path) and list(tmp_path.iterdir()) == []
    capsys.readouterr()
    for bad, key in (("samples=many", "samples"), ("atol=big", "atol"), ("samples=0", "samples")):
        assert X.main([bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: {key}:"), err


def test_evaluate_without_checkpoint_takes_the_shipped_policy(tmp_path, monkeypatch):
    from rockrl import evaluate as E

    _checkpoint(tmp_path / "shipped.pt")
    monkeypatch.setattr(E, "SHIPPED_POLICY", tmp_path / "shipped.pt")
    cfg = E.resolve_eval_runtime(compose(["device=cpu", "episodes=2"]))
    assert cfg.checkpoint == str(tmp_path / "shipped.pt")
    assert cfg.sim.num_envs == 2  # auto envs: no more than the episodes asked for
    cfg = E.resolve_eval_runtime(compose(["device=cpu", "sim.num_envs=3", "checkpoint=x.pt"]))
    assert (cfg.checkpoint, cfg.sim.num_envs, cfg.episodes) == ("x.pt", 3, 4)  # explicit choices stay


def test_the_shipped_policy_loads_and_exports(tmp_path):
    from rockrl.evaluate import SHIPPED_POLICY

    if not SHIPPED_POLICY.is_file():
        pytest.skip(f"no shipped policy at {SHIPPED_POLICY}")
    report = X.export_onnx(SHIPPED_POLICY, tmp_path / "shipped.onnx", samples=256)
    assert report["max_abs_action_diff"] <= 1e-4
