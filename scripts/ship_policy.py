"""Ship a trained policy: ``python scripts/ship_policy.py <run dir or last.pt> [name]``.

Writes into assets/policies/:
- ``<name>.pt``: the checkpoint without the optimizer state (policy + value weights, frames, the resolved config
  it was trained with, config-group choices) - what ``python -m rockrl.evaluate`` loads when no checkpoint is
  given (rockrl.evaluate.SHIPPED_POLICY, name ``rockrl_ppo``);
- ``<name>.yaml``: that config, readable;
- ``<name>.onnx``: the deployed controller (rockrl.export), checked against the torch actor.
"""

import sys
from pathlib import Path

from omegaconf import OmegaConf

from rockrl.util.checkpoint import load_checkpoint, save_checkpoint
from rockrl.export import export_onnx

ROOT = Path(__file__).resolve().parents[1]


def main(argv):
    if not argv:
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        return 2
    src = Path(argv[0])
    name = argv[1] if len(argv) > 1 else "rockrl_ppo"
    ckpt = load_checkpoint(src)
    out = ROOT / "assets" / "policies"
    keep = {k: v for k, v in ckpt.items() if k not in ("optimizer", "rng_ranks", "rank_param_digests")}
    keep["optimizer"] = {}  # not needed to evaluate or fine-tune from (resume from the run dir for that)
    pt = save_checkpoint(out / f"{name}.pt", keep)
    OmegaConf.save(OmegaConf.create(ckpt["config"]), out / f"{name}.yaml")
    report = export_onnx(pt, out / f"{name}.onnx")
    print(f"shipped {pt} ({pt.stat().st_size / 1e3:.0f} kB, {ckpt['frames']} frames), {out / (name + '.yaml')}, "
          f"{report['onnx']} (max |ONNX - torch| {report['max_abs_action_diff']:.1e})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
