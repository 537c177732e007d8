"""How a policy's episodes go, one line each: where it reaches the goal, how long it stays, whether and when it
throws the rock, where the rock ends, and how often each command saturates.

    python scripts/episode_anatomy.py checkpoint=outputs/run/checkpoints/best.pt sim.num_envs=8 device=cpu
    python scripts/episode_anatomy.py sim.num_envs=256 device=cuda:0 out=anatomy.json    # the shipped policy

Any override of the training config (``+scenario=sand``, ``seed=...``) applies; ``out=PATH`` also writes the table
as JSON. The policy acts deterministically (the Gaussian's mean), as ``rockrl.evaluate`` runs it (with
``policy_action=sample`` it samples from the Gaussian, as it did in training), for one episode
per env from ``env.set_seed(seed)`` (seed 12345 unless given). Columns: success (C_goal at the last step), the first
and last step with C_goal's proximity part and the number of such steps, the first step with the rock faster than
task.rock_thrown_speed both absolutely and relative to the bucket (the env's ``rock_thrown``), the rock's final offset from the goal (x, z; m) and from the bucket centre (m), the fraction
of steps each command (boom, arm, bucket) is at +-1 (the JSON also has each one's mean, as the env clips it), the share of the near-goal steps whose command drives its
cylinder into an end stop (within STOP_TOL_M of the stroke limit it pushes toward: a command with no effect), and
the std the policy would sample with (the Gaussian's scale, mean over the three cylinders, and per cylinder; its
learned std, whose mean the env runs) averaged over the steps before the rock first comes near the goal and over the
steps it is near it: with ``ppo.std_mode=state`` the two differ where the policy learned to explore in one phase and
not in the other. The JSON also splits the std per cylinder by phase: on the way (before the goal and before any
throw), after the rock was thrown (a state where no command changes the return), and, over the steps before any throw,
at commands that drive into an end stop against the other commands. Two columns show a carry that overshoots: the
share of the on-the-way steps each command is at +-1, and the first step before any throw at which the rock has
passed the goal along x (beyond it by more than task.delta_prox, in the direction the rock travelled from its start),
with the rock's height offset from the goal there (m; negative: below it)."""

from __future__ import annotations

import sys

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl import evaluate as E
from rockrl.config import compose, load_callable, user_errors_exit
from rockrl.util.checkpoint import load_checkpoint
from rockrl.util.jsonio import write_json

# A command counts as driving into an end stop when its cylinder is within this of the stroke limit it pushes
# toward (m): there the stroke cannot move, so the command has no effect on the machine.
STOP_TOL_M = 0.005


def into_end_stop(q: torch.Tensor, action: torch.Tensor, q_lo: torch.Tensor, q_hi: torch.Tensor,
                  tol: float = STOP_TOL_M) -> torch.Tensor:
    """Per (env, cylinder): the command drives its cylinder into the stroke limit it is at (q in m, within ``tol``
    of ``q_lo`` and retracting, or of ``q_hi`` and extending), so the machine cannot follow it."""
    return ((q <= q_lo + tol) & (action < 0)) | ((q >= q_hi - tol) & (action > 0))


def passed_goal(offset_x: np.ndarray, start_offset_x: np.ndarray, tol: float) -> np.ndarray:
    """Per (step, env): the rock has passed the goal along x, i.e. its offset from the goal (m, rock - goal) has the
    opposite sign of the offset at the start by more than ``tol`` (it travelled through the goal's x and beyond)."""
    return offset_x * -np.sign(start_offset_x) > tol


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
    start = (td["raw", "rock_pos"] - td["raw", "goal"]).cpu().numpy()  # [envs, (x, z)] before the first step
    horizon, n = int(cfg.task.horizon), int(env.batch_size[0])
    prox, thrown = float(cfg.task.delta_prox), float(cfg.task.rock_thrown_speed)
    near, fast, std, stop, offsets, cmd = [], [], [], [], [], []
    q_lo, q_hi = env.obs_lo[:3], env.obs_hi[:3]  # the cylinders' stroke limits (m)
    exploration = ExplorationType.RANDOM if cfg.policy_action == "sample" else ExplorationType.DETERMINISTIC
    with torch.no_grad(), set_exploration_type(exploration):
        for _ in range(horizon):
            q = td["raw", "q"]  # the strokes the command acts from
            td = env.step(actor(td))
            stop.append(into_end_stop(q, td["action"], q_lo, q_hi).cpu())
            std.append(td["scale"].cpu())  # the Gaussian's scale per cylinder (ProbabilisticActor writes loc, scale)
            raw = td["next", "raw"]
            offsets.append((raw["rock_pos"] - raw["goal"]).cpu())
            near.append((offsets[-1].abs() < prox).all(-1))
            fast.append((raw["rock_thrown_speed"].reshape(n) > thrown).cpu())  # the env's criterion (rock_thrown)
            cmd.append(td["action"].clamp(-1.0, 1.0).cpu())  # the command the env ran (it clips at +-1)
            last = td["next"]
            td = env.step_mdp(td)
    near, fast = torch.stack(near).numpy(), torch.stack(fast).numpy()
    cmd = torch.stack(cmd).numpy()  # [steps, envs, cylinders], in [-1, 1]
    sat = (np.abs(cmd) >= 0.99).astype(np.float32)  # the command at (or beyond, before the clip) +-1
    std = torch.stack(std).numpy()  # [steps, envs, cylinders]
    stop = torch.stack(stop).float().numpy()  # [steps, envs, cylinders]: the command drives into an end stop
    offsets = torch.stack(offsets).numpy()  # [steps, envs, (x, z)]: rock - goal, m
    passed = passed_goal(offsets[..., 0], start[None, :, 0], prox)  # [steps, envs]
    raw, ep = last["raw"], last["episode"]
    offset = offsets[-1]  # [envs, (x, z)] at the last step
    to_bucket = (raw["rock_pos"] - raw["bucket_pos"]).norm(dim=-1).cpu().numpy()
    first = lambda m: int(np.argmax(m)) + 1 if m.any() else None  # noqa: E731  (steps counted from 1)
    mean_or_none = lambda x: round(float(x.mean()), 3) if x.size else None  # noqa: E731
    per_cylinder = lambda x: [round(float(v), 3) for v in x.mean(0)] if x.size else None  # noqa: E731
    cylinder_means = lambda x, m: [round(float(x[m[:, c], c].mean()), 3) if m[:, c].any() else None  # noqa: E731
                                   for c in range(3)]  # per cylinder, over the steps where m holds
    rows = []
    for i in range(n):
        steps = np.nonzero(near[:, i])[0]
        before = std[:int(steps[0]), i] if len(steps) else std[:, i]
        thrown_at = first(fast[:, i])
        t_lost = thrown_at - 1 if thrown_at else horizon  # index of the first thrown step
        held = stop[:t_lost, i] > 0  # the steps before the throw (all, if none), split by end stop
        on_the_way = min(t_lost, len(before))  # steps before the goal and before any throw
        passed_at = first(passed[:t_lost, i])
        rows.append({"env": i, "success": bool(ep["success"][i].item() > 0.5),
                     "first_near_goal": first(near[:, i]), "last_near_goal": int(steps[-1]) + 1 if len(steps) else None,
                     "steps_near_goal": int(len(steps)), "thrown_at": thrown_at,
                     "rock_thrown": bool(ep["rock_thrown"][i].item() > 0.5),  # the env's episode info
                     "rock_offset_xz": [round(float(v), 3) for v in offset[i]],
                     "rock_to_bucket": round(float(to_bucket[i]), 3),
                     "saturated": [round(float(v), 2) for v in sat[:, i].mean(0)],
                     "mean_command": [round(float(v), 3) for v in cmd[:, i].mean(0)],
                     "saturated_on_the_way": per_cylinder(sat[:on_the_way, i]),
                     "passed_goal_at": passed_at,
                     "z_offset_passing": round(float(offsets[passed_at - 1, i, 1]), 3) if passed_at else None,
                     "std_before_goal": mean_or_none(before), "std_near_goal": mean_or_none(std[steps, i]),
                     "std_before_goal_per_cylinder": per_cylinder(before),
                     "std_near_goal_per_cylinder": per_cylinder(std[steps, i]),
                     "into_stop_near_goal_per_cylinder": per_cylinder(stop[steps, i]),
                     "std_on_the_way_per_cylinder": per_cylinder(std[:on_the_way, i]),
                     "std_after_thrown_per_cylinder": per_cylinder(std[t_lost:, i]),
                     "std_into_stop_per_cylinder": cylinder_means(std[:t_lost, i], held),
                     "std_free_per_cylinder": cylinder_means(std[:t_lost, i], ~held)})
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
    passing = [r for r in rows if r["passed_goal_at"] is not None]
    lines.append(f"the rock passed the goal along x before any throw in {len(passing)} (height offset there "
                 + (", ".join(f"{r['z_offset_passing']:+.2f}" for r in passing) or "-") + " m)")
    cols = [[r["saturated_on_the_way"][c] for r in rows if r["saturated_on_the_way"]] for c in range(3)]
    lines.append("share of the on-the-way steps each command is at +-1 (boom, arm, bucket): "
                 + ", ".join(f"{np.mean(c):.2f}" if c else "-" for c in cols))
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
        vals = [r["into_stop_near_goal_per_cylinder"] for r in near if r["into_stop_near_goal_per_cylinder"]]
        if vals:
            lines.append("  share of the near-goal steps whose command drives into an end stop (boom, arm, bucket): "
                         + ", ".join(f"{v:.2f}" for v in np.mean(vals, axis=0)))
    for key, what in (("std_on_the_way_per_cylinder", "on the way (before the goal and any throw)"),
                      ("std_after_thrown_per_cylinder", "after the rock was thrown"),
                      ("std_into_stop_per_cylinder", "commands into an end stop, before any throw"),
                      ("std_free_per_cylinder", "the other commands, before any throw")):
        cols = [[r[key][c] for r in rows if r[key] and r[key][c] is not None] for c in range(3)]
        lines.append(f"policy std {what} (boom, arm, bucket): "
                     + ", ".join(f"{np.mean(c):.3f}" if c else "-" for c in cols))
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
