"""Export a trained actor to ONNX for deployment: ``python -m rockrl.export [checkpoint=...] [out=...]``.

The exported graph is the deterministic controller end to end, in the machine's units:

    input  ``observation``    float32 [B, 17]  raw o_t: cylinder positions (m), speeds (m/s), forces (kN),
                                                bucket centre, rock CoM, goal (x, z; m, base frame), pitch,
                                                roll (rad) -- the layout of rockrl.task.env's table
    output ``action``         float32 [B, 3]   normalised boom/arm/bucket command in [-1, 1]
    output ``cylinder_speed`` float32 [B, 3]   the same in m/s (action x task.action_scale)

It contains the env's observation normalisation (bounds from the checkpoint's machine config, also stored in
the model's metadata), the policy MLP and the clip: what rockrl.evaluate runs. After writing, the ONNX model
is run with onnxruntime on sample observations (uniform over the observation box, plus its corners) and
compared with the torch actor; a difference above ``atol`` is an error.

Keys (Hydra overrides of conf/export.yaml, all optional): checkpoint=PATH (default: the shipped policy, rockrl.evaluate.SHIPPED_POLICY)
out=FILE.onnx (default outputs/export/<checkpoint name>.onnx) samples=4096 atol=1e-4 (of the [-1, 1] command).
Only the memoryless MLP policy is exported (ppo.policy=mlp, ppo.frame_stack=1).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from rockrl.learn import ppo as P
from rockrl.util.checkpoint import load_checkpoint
from rockrl.config import from_container
from rockrl.task.env import normalise_observation, observation_bounds
from rockrl.util.errors import ConfigError, RockRLError, require


class DeployedController(nn.Module):
    """raw observation -> (action in [-1, 1], cylinder speed in m/s): normalise, MLP mean, clip, scale."""

    def __init__(self, mlp: nn.Module, obs_lo: np.ndarray, obs_hi: np.ndarray, action_scale, relative: bool = False):
        super().__init__()
        self.mlp = mlp
        self.relative = bool(relative)  # task.observation=relative: the relative positions appended
        self.register_buffer("obs_lo", torch.as_tensor(obs_lo, dtype=torch.float32))
        self.register_buffer("obs_hi", torch.as_tensor(obs_hi, dtype=torch.float32))
        self.register_buffer("action_scale", torch.as_tensor(list(action_scale), dtype=torch.float32))

    def normalise(self, observation: torch.Tensor) -> torch.Tensor:
        """Raw o_t -> the policy's [-1, 1] input, as the env computes it (rockrl.task.env.normalise_observation)."""
        return normalise_observation(observation, self.obs_lo, self.obs_hi, self.relative)

    def forward(self, observation: torch.Tensor):
        action = self.mlp(self.normalise(observation)).clamp(-1.0, 1.0)
        return action, action * self.action_scale


def mean_network(actor) -> nn.Module:
    """The network that maps the normalised observation to the Gaussian's mean (the deterministic action): the MLP,
    or with ppo.std_mode=state its first action_dim outputs (rockrl.learn.ppo.mean_network)."""
    net = P.mean_network(actor)
    if net is None:
        raise ConfigError("export: the actor has no MLP mean network (rockrl.learn.ppo.make_actor layout)")
    return net


def load_controller(checkpoint: str | Path) -> tuple[DeployedController, object, dict]:
    """(DeployedController, the torch actor, checkpoint) from a rockrl.train checkpoint."""
    from rockrl.sim.excavator import ExcavatorParams

    ckpt = load_checkpoint(checkpoint, map_location="cpu")
    cfg = ckpt["config"]
    ppo = from_container(cfg["ppo"])
    require(not P.is_recurrent(ppo) and P.frame_stack(ppo) == 1, "ppo.policy",
            "export supports the memoryless MLP policy only (ppo.policy=mlp, ppo.frame_stack=1)")
    from rockrl.evaluate import load_policy

    actor = load_policy(checkpoint, int(ckpt.get("obs_dim") or 17), int(ckpt.get("action_dim") or 3), "cpu", ckpt)
    lo, hi = observation_bounds(ExcavatorParams.from_cfg(from_container(cfg["machine"])))
    scale = cfg["task"]["action_scale"]
    relative = cfg["task"]["observation"] == "relative"
    return DeployedController(mean_network(actor), lo, hi, scale, relative).eval(), actor, ckpt


def sample_observations(lo: np.ndarray, hi: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` raw observations uniform in the box [lo, hi] (plus 5 % beyond, to exercise the clip)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-0.05, 1.05, size=(n, len(lo)))
    return (lo + u * (hi - lo)).astype(np.float32)


def torch_reference(actor, controller: DeployedController, raw: np.ndarray) -> np.ndarray:
    """The torch actor's deterministic action (as rockrl.evaluate runs it) on raw observations."""
    norm = controller.normalise(torch.as_tensor(raw))
    with torch.no_grad():
        loc = actor(TensorDict({P.OBS_KEY: norm}, batch_size=[len(norm)]))["loc"]
    return loc.clamp(-1.0, 1.0).numpy()


def export_onnx(checkpoint: str | Path, out: str | Path, samples: int = 4096, atol: float = 1e-4) -> dict:
    """Write the ONNX controller and check it against the torch actor; returns the check's report."""
    import onnx
    import onnxruntime as ort

    controller, actor, ckpt = load_controller(checkpoint)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.as_tensor(sample_observations(controller.obs_lo.numpy(), controller.obs_hi.numpy(), 8))
    tmp = out.with_name(out.name + ".tmp")
    torch.onnx.export(controller, (example,), str(tmp), input_names=["observation"],
                      output_names=["action", "cylinder_speed"], dynamic_shapes=({0: torch.export.Dim("batch")},),
                      dynamo=True, external_data=False, verbose=False)
    model = onnx.load(str(tmp))
    meta = {"obs_lo": controller.obs_lo.tolist(), "obs_hi": controller.obs_hi.tolist(),
            "action_scale": controller.action_scale.tolist(), "relative_observation": controller.relative,
            "frames": int(ckpt.get("frames", 0)), "source": str(checkpoint)}
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=json.dumps(v))
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp))
    tmp.replace(out)  # atomic: a partial file never carries the final name

    lo, hi = controller.obs_lo.numpy(), controller.obs_hi.numpy()
    corners = np.stack([lo, hi, 0.5 * (lo + hi)]).astype(np.float32)
    raw = np.concatenate([sample_observations(lo, hi, int(samples)), corners])
    onnx_runtime = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    action, speed = onnx_runtime.run(None, {"observation": raw})
    ref = torch_reference(actor, controller, raw)
    err = float(np.abs(action - ref).max())
    speed_err = float(np.abs(speed - ref * controller.action_scale.numpy()).max())
    report = {"onnx": str(out), "checkpoint": str(checkpoint), "samples": int(len(raw)),
              "max_abs_action_diff": err, "max_abs_speed_diff_m_s": speed_err, "atol": atol}
    if not (err <= atol and speed_err <= atol):
        raise RockRLError(f"export: ONNX and torch actions differ by {max(err, speed_err):.3g} > atol={atol} "
                          f"on {len(raw)} sample observations ({out})")
    return report


def run_export(cfg) -> dict:
    """The export of the composed conf/export.yaml ``cfg``; prints and returns the check's report."""
    from rockrl.evaluate import SHIPPED_POLICY

    ckpt = Path(str(cfg.checkpoint)) if cfg.checkpoint is not None else Path(SHIPPED_POLICY)
    out = Path(str(cfg.out)) if cfg.out is not None else Path("outputs") / "export" / f"{ckpt.stem}.onnx"
    try:
        samples = int(cfg.samples)
    except (TypeError, ValueError):
        raise ConfigError(f"samples: must be an integer, got {cfg.samples!r}") from None
    require(samples >= 1, "samples", "must be >= 1", samples)
    try:
        atol = float(cfg.atol)
    except (TypeError, ValueError):
        raise ConfigError(f"atol: must be a number, got {cfg.atol!r}") from None
    require(atol >= 0, "atol", "must be >= 0", atol)
    report = export_onnx(ckpt, out, samples=samples, atol=atol)
    print(f"wrote {report['onnx']}: ONNX vs torch actor on {report['samples']} observations, max |diff| "
          f"{report['max_abs_action_diff']:.2e} (action), {report['max_abs_speed_diff_m_s']:.2e} m/s (speed)")
    return report


def _hydra_entry():
    from rockrl.config import tool_app

    return tool_app("export", lambda cfg, hc: run_export(cfg))


def main(argv: list[str] | None = None) -> int:
    """``python -m rockrl.export [overrides]``: a Hydra app of conf/export.yaml; returns the exit status (2 and one
    line ``error: ...`` for a bad key, value or checkpoint)."""
    from rockrl.config import cli_status

    return cli_status(_hydra_entry(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
