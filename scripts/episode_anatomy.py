"""How a policy's episodes go, one line each: where it reaches the goal, how long it stays, whether and when it
throws the rock, where the rock ends, and how often each command saturates.

    python scripts/episode_anatomy.py checkpoint=outputs/run/checkpoints/best.pt sim.num_envs=8 device=cpu
    python scripts/episode_anatomy.py sim.num_envs=256 device=cuda:0 out=anatomy.json    # the shipped policy

Any override of the training config (``+scenario=sand``, ``seed=...``) applies; ``out=PATH`` also writes the table
as JSON. The policy acts deterministically (the Gaussian's mean), as ``rockrl.evaluate`` runs it, for one episode
per env from ``env.set_seed(seed)`` (seed 12345 unless given). Columns: success (C_goal at the last step), the first
and last step with C_goal's proximity part and the number of such steps, the first step with the rock faster than
task.rock_thrown_speed, the rock's final offset from the goal (x, z; m) and from the bucket centre (m), the
fraction of steps each command (boom, arm, bucket) is at +-1, and the std the policy would sample with (the
Gaussian's scale, mean over the three cylinders, and per cylinder; its learned std, whose mean the env runs)
averaged over the steps before the rock first comes near the goal and over the steps it is near it: with ``ppo.std_mode=state`` the two
differ where the policy learned to explore in one phase and not in the other.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl import evaluate as E
from rockrl.config import compose, load_callable, user_errors_exit
from rockrl.util.checkpoint import load_checkpoint
from rockrl.util.jsonio import write_json


def anatomy(cfg) -> list[dict]:
    """One row per env (module docstring) for the composed config ``cfg`` (its ``checkpoint``, or the shipped
    policy)."""
    cfg = E.resolve_eval_runtime(cfg)
    ckpt = load_checkpoint(cfg.checkpoint, map_location="cpu")
    cfg = E.with_policy_observation(cfg, ckpt)
    env, actor = E.policy_and_env(load_callable(cfg.env_factory, "env_factory")(cfg), cfg.checkpoint, ckpt,
                                  torch.device(cfg.device))
    env.set_seed(int(cfg.seed))
    td = env.reset()
    horizon, n = int(cfg.task.horizon), int(env.batch_size[0])
    prox, thrown = float(cfg.task.delta_prox), float(cfg.task.rock_thrown_speed)
    near, fast, sat, std = [], [], [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(horizon):
            td = env.step(actor(td))
            std.append(td["scale"].cpu())  # the Gaussian's scale per cylinder (ProbabilisticActor writes loc, scale)
            raw = td["next", "raw"]
            near.append(((raw["rock_pos"] - raw["goal"]).abs() < prox).all(-1).cpu())
            fast.append((raw["rock_speed"].reshape(n) > thrown).cpu())
            sat.append((td["action"].abs() >= 0.99).cpu())
            last = td["next"]
            td = env.step_mdp(td)
    near, fast, sat = torch.stack(near).numpy(), torch.stack(fast).numpy(), torch.stack(sat).float().numpy()
    std = torch.stack(std).numpy()  # [steps, envs, cylinders]
    raw, ep = last["raw"], last["episode"]
    offset = (raw["rock_pos"] - raw["goal"]).cpu().numpy()
    to_bucket = (raw["rock_pos"] - raw["bucket_pos"]).norm(dim=-1).cpu().numpy()
    first = lambda m: int(np.argmax(m)) + 1 if m.any() else None  # noqa: E731  (steps counted from 1)
    mean_or_none = lambda x: round(float(x.mean()), 3) if x.size else None  # noqa: E731
    per_cylinder = lambda x: [round(float(v), 3) for v in x.mean(0)] if x.size else None  # noqa: E731
    rows = []
    for i in range(n):
        steps = np.nonzero(near[:, i])[0]
        before = std[:int(steps[0]), i] if len(steps) else std[:, i]
        rows.append({"env": i, "success": bool(ep["success"][i].item() > 0.5),
                     "first_near_goal": first(near[:, i]), "last_near_goal": int(steps[-1]) + 1 if len(steps) else None,
                     "steps_near_goal": int(len(steps)), "thrown_at": first(fast[:, i]),
                     "rock_offset_xz": [round(float(v), 3) for v in offset[i]],
                     "rock_to_bucket": round(float(to_bucket[i]), 3),
                     "saturated": [round(float(v), 2) for v in sat[:, i].mean(0)],
                     "std_before_goal": mean_or_none(before), "std_near_goal": mean_or_none(std[steps, i]),
                     "std_before_goal_per_cylinder": per_cylinder(before),
                     "std_near_goal_per_cylinder": per_cylinder(std[steps, i])})
    env.close()
    return rows


def format_rows(rows: list[dict]) -> str:
    head = ("env success near-goal(first..last, steps) thrown-at rock-goal(x,z) m rock-bucket m saturated(boom,arm,bucket)"
            " std(before goal, near it)")
    lines = [head]
    for r in rows:
        span = f"{r['first_near_goal']}..{r['last_near_goal']} ({r['steps_near_goal']})" if r["steps_near_goal"] else "-"
        lines.append(f"{r['env']:>3} {str(r['success']):>7} {span:>24} {str(r['thrown_at'] or '-'):>9} "
                     f"{r['rock_offset_xz']!s:>16} {r['rock_to_bucket']:>13} {r['saturated']!s:>24} "
                     f"{r['std_before_goal']!s:>6} {r['std_near_goal']!s:>6}")
    ok = sum(r["success"] for r in rows)
    lines.append(f"success {ok}/{len(rows)}; near the goal at some step {sum(r['steps_near_goal'] > 0 for r in rows)}; "
                 f"thrown {sum(r['thrown_at'] is not None for r in rows)}")
    stds = [(r["std_before_goal"], r["std_near_goal"]) for r in rows if r["std_near_goal"] is not None]
    if stds:
        lines.append(f"policy std before the goal {np.mean([a for a, _ in stds if a is not None]):.3f}, near it "
                     f"{np.mean([b for _, b in stds]):.3f} (mean over the {len(stds)} envs that came near it)")
        near = [r for r in rows if r["std_near_goal"] is not None]
        for key, what in (("std_before_goal_per_cylinder", "before the goal"), ("std_near_goal_per_cylinder", "near it")):
            vals = [r[key] for r in near if r[key] is not None]
            if vals:
                lines.append(f"  per cylinder (boom, arm, bucket) {what}: "
                             + ", ".join(f"{v:.3f}" for v in np.mean(vals, axis=0)))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    args = list(sys.argv[1:] if argv is None else argv)
    out = next((a.split("=", 1)[1] for a in args if a.startswith("out=")), None)
    args = [a for a in args if not a.startswith("out=")]
    defaults = [] if any(a.lstrip("+").startswith("scenario=") for a in args) else ["+scenario=training"]
    defaults += [] if any(a.startswith("seed=") for a in args) else ["seed=12345"]
    with user_errors_exit(discard_run_dir=False):
        cfg = compose([*defaults, *args])
        rows = anatomy(cfg)
    print(format_rows(rows))
    if out:
        write_json(out, {"checkpoint": str(cfg.checkpoint), "rows": rows})
    return rows


if __name__ == "__main__":
    main()
