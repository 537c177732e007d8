"""Why does the scripted controller fail? Per-step traces and a failure classification, per episode.

    PYTHONPATH=$PWD python dev/sand_failures.py --scenario sand --batches 6 --envs 4 --seed 0 \
        --out outputs/sand_failures/sand_base.json [--ctrl key=value ...] [hydra overrides ...]

Runs the scripted controller (built as ``rockrl.evaluate baseline=true`` builds it: ``rockrl.learn.demos.controller_for``,
or ``ScriptedCapturePolicy(env, **ctrl)`` when ``--ctrl`` gives constructor parameters) on ``batches`` x ``envs``
episodes at the default simulation fidelity on the CPU. Batch b uses env seed ``seed + b`` (the randomisation
depends on the seed only, so the same seeds give the same rocks, goals and beds in every material and for every
controller variant). ``--policy CKPT`` runs a trained policy instead (deterministic, as ``rockrl.evaluate`` runs it);
it has no phases, so the dig starts where the bucket tip first goes below the surface and the phase columns read -1.
Records per step: rock CoM (base frame x, y, z), rock speed, bucket centre, bucket tip and
frame-B angle (world frame, the controller's forward kinematics), the controller's phase, C_goal and its parts
(|dx|, |dz| < delta_prox, tilt < delta_tilt). Each episode is classified (``classify``), a table is printed and
everything (summary + per-step traces) goes to the json.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl.util.checkpoint import load_checkpoint
from rockrl.config import compose, resolve_runtime
from rockrl.learn.demos import controller_for
from rockrl.task.env import make_env
from rockrl.evaluate import policy_and_env
from rockrl.task.scripted import PHASES, ScriptedCapturePolicy

IN_BUCKET_DIST = 0.9  # m, rock CoM to bucket centre
IN_BUCKET_RISE = 0.25  # m, rock CoM above its resting height before the dig
HOLD = 10  # steps: a capture / loss counts once it lasts this long


def _parse_ctrl(items):
    kw = {}
    for it in items or []:
        k, _, v = it.partition("=")
        kw[k] = float(v)
    return kw


def run_batch(cfg, seed: int, ctrl_kw: dict, policy_ckpt: str | None = None) -> list[dict]:
    env = base = make_env(cfg)
    make = functools.partial(ScriptedCapturePolicy, **ctrl_kw) if ctrl_kw else None
    ctrl = controller_for(base, cfg, make)  # the actor with no --policy; its kinematics (tip, frame-B angle) always
    act = ctrl
    if policy_ckpt:
        env, act = policy_and_env(base, policy_ckpt, load_checkpoint(policy_ckpt), torch.device(cfg.device))
    env.set_seed(seed)
    td = env.reset()
    n, horizon = base.num_envs, base.horizon
    dp, dtilt = base.reward_params.delta_prox, base.reward_params.delta_tilt
    push, pull = base.push_limit_kN.cpu().numpy().astype(float), base.pull_limit_kN.cpu().numpy().astype(float)
    rec = {k: [] for k in ("rock", "rock_speed", "centre", "tip", "alpha", "phase", "goal", "pitch", "roll",
                           "c_goal", "ok_x", "ok_z", "ok_tilt", "q", "force_ratio")}
    done_at = np.full(n, -1)
    ep_info = [None] * n
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(horizon):
            td = act(td)
            # phase that chose this action (transitions apply from the next call); none for a trained policy
            phase = ctrl.phase.copy() if act is ctrl else np.full(n, -1)
            td = env.step(td)
            nxt = td.get("next")
            raw = nxt.get("raw")
            rock = base.views["rock_pos_base"].detach().cpu().numpy().copy()
            q = raw["q"].cpu().numpy().astype(float)
            pitch = raw["pitch"][:, 0].cpu().numpy().astype(float)
            k = ctrl.exc.forward_kinematics_batch(q)
            tip = ctrl.to_world(k["bucket_tip"], pitch)
            goal = raw["goal"].cpu().numpy().astype(float)
            d = np.abs(raw["rock_pos"].cpu().numpy() - goal)
            roll = raw["roll"][:, 0].cpu().numpy().astype(float)
            ok_t = (np.abs(pitch) < dtilt) & (np.abs(roll) < dtilt)
            rec["rock"].append(rock)
            rec["rock_speed"].append(raw["rock_speed"][:, 0].cpu().numpy().copy())
            rec["centre"].append(raw["bucket_pos"].cpu().numpy().copy())
            rec["tip"].append(tip)
            rec["alpha"].append(k["bucket_angle"] + pitch)
            rec["phase"].append(phase)
            rec["goal"].append(goal)
            rec["pitch"].append(pitch)
            rec["roll"].append(roll)
            rec["ok_x"].append(d[:, 0] < dp)
            rec["ok_z"].append(d[:, 1] < dp)
            rec["ok_tilt"].append(ok_t)
            rec["c_goal"].append((d[:, 0] < dp) & (d[:, 1] < dp) & ok_t)
            rec["q"].append(q)
            f = raw["cylinder_force"].cpu().numpy().astype(float)  # kN, signed: push > 0
            rec["force_ratio"].append(np.where(f >= 0, f / push, f / pull))  # signed fraction of relief capacity
            done = nxt.get("done").reshape(n).cpu().numpy()
            for i in np.nonzero(done & (done_at < 0))[0]:
                done_at[i] = t
                ep = nxt.get("episode")[i]
                ep_info[i] = {kk: float(ep.get(kk).float().reshape(-1)[0]) for kk in ep.keys()}
            if (done_at >= 0).all():
                break
            td = env.step_mdp(td)
    env.close()
    arr = {k: np.stack(v, 0) for k, v in rec.items()}  # (T, n, ...)
    out = []
    for i in range(n):
        T = done_at[i] + 1 if done_at[i] >= 0 else len(arr["phase"])
        tr = {k: v[:T, i] for k, v in arr.items()}
        tr["seed"], tr["env"], tr["episode"] = seed, i, ep_info[i] or {}
        out.append(tr)
    return out


def _runs(mask: np.ndarray, hold: int) -> np.ndarray:
    """Steps where ``mask`` has held for ``hold`` consecutive steps (the first step of each such run)."""
    m = mask.astype(int)
    c = np.convolve(m, np.ones(hold, int), "valid")  # c[t] = sum m[t:t+hold]
    return np.nonzero(c == hold)[0]


def classify(tr: dict, surface_z: float, dp: float) -> dict:
    """One episode -> its class and the numbers behind it."""
    rock, centre, phase = tr["rock"], tr["centre"], tr["phase"]
    T = len(phase)
    info = tr["episode"]
    success = bool(info.get("success", 0.0) > 0.5)
    # the dig starts at the descend phase (scripted) or where the tip first goes 5 cm below the surface (a policy)
    started = np.nonzero(phase >= 1)[0] if (phase >= 0).any() else np.nonzero(tr["tip"][:, 1] < surface_z - 0.05)[0]
    t_dig = int(started[0]) if len(started) else 0
    z_rest = float(rock[t_dig, 2])
    dist = np.linalg.norm(rock[:, [0, 2]] - centre, axis=1)
    in_bucket = (dist < IN_BUCKET_DIST) & (rock[:, 2] > z_rest + IN_BUCKET_RISE)
    cap = _runs(in_bucket, HOLD)
    t_cap = int(cap[0]) if len(cap) else -1
    t_lost = -1
    if t_cap >= 0:
        out_runs = _runs(~in_bucket[t_cap:], HOLD)
        t_lost = int(out_runs[0]) + t_cap if len(out_runs) else -1
    d_goal = np.abs(rock[:, [0, 2]] - tr["goal"])
    first = lambda p: int(np.nonzero(phase == p)[0][0]) if (phase == p).any() else -1  # noqa: E731
    row = {"seed": int(tr["seed"]), "env": int(tr["env"]), "steps": T, "success": success,
           "ever_success": bool(tr["c_goal"].any()), "final_phase": PHASES[int(phase[-1])] if phase[-1] >= 0 else "-",
           "t_descend": first(1), "t_drag": first(2), "t_curl": first(3), "t_carry": first(4),
           "t_capture": t_cap, "t_lost": t_lost,
           "rock_x0": float(rock[t_dig, 0]), "rock_z_rest": z_rest,
           "rock_dx_before_capture": float(rock[t_cap if t_cap >= 0 else -1, 0] - rock[t_dig, 0]),
           "final_dx": float(rock[-1, 0] - tr["goal"][-1, 0]), "final_dz": float(rock[-1, 2] - tr["goal"][-1, 1]),
           "final_rock_bucket_dist": float(dist[-1]), "max_rock_speed": float(info.get("max_rock_speed", math.nan)),
           "max_rock_z": float(rock[:, 2].max()), "final_ok_x": bool(tr["ok_x"][-1]), "final_ok_z": bool(tr["ok_z"][-1]),
           "final_ok_tilt": bool(tr["ok_tilt"][-1]), "max_tilt": float(info.get("max_tilt", math.nan)),
           "min_tip_depth": float(surface_z - tr["tip"][:, 1].min())}
    if "force_ratio" in tr:  # the last 60 steps: cylinders at relief (|F| / capacity > 0.97) and moving?
        fr, qq = np.abs(tr["force_ratio"][-60:]), tr["q"][-60:]
        row["final_relief_frac"] = [float(x) for x in (fr > 0.97).mean(0)]
        row["final_stroke_travel"] = [float(x) for x in np.abs(np.diff(qq, axis=0)).sum(0)]
        row["final_tip_z_above_surface"] = float(tr["tip"][-1, 1] - surface_z)
        row["final_alpha"] = float(tr["alpha"][-1])
    if t_lost >= 0:
        row.update(lost_phase=PHASES[int(phase[t_lost])] if phase[t_lost] >= 0 else "policy", lost_tip_z_above_surface=float(tr["tip"][t_lost, 1] - surface_z),
                   lost_alpha=float(tr["alpha"][t_lost]), lost_goal_dx=float(rock[t_lost, 0] - tr["goal"][t_lost, 0]),
                   lost_rock_bucket_dx=float(rock[t_lost, 0] - centre[t_lost, 0]))
    if success:
        cls = "success"
    elif abs(float(rock[-1, 1])) > 1.0 or float(rock[-1, 0]) < -13.0:
        cls = "rock out of reach (truncated)"
    elif row["max_rock_speed"] > 4.0:
        cls = "rock thrown"
    elif t_cap < 0:
        if first(3) < 0 and phase[-1] >= 0:
            cls = f"never captured: stuck in {row['final_phase']}"
        elif abs(row["rock_dx_before_capture"]) > 0.3:
            cls = "never captured: rock pushed (moved > 0.3 m in x)"
        else:
            cls = "never captured: bucket missed the rock"
    elif t_lost >= 0 and not in_bucket[-HOLD:].any():
        cls = f"captured then lost during {row['lost_phase']}"
    elif (d_goal[-1] < 2.5 * dp).all():
        if row["final_ok_x"] and row["final_ok_z"]:
            cls = "at goal, cabin tilt outside tolerance"
        else:
            cls = "carried to near goal (< 0.5 m), outside tolerance"
    else:
        cls = "timed out while carrying (> 0.5 m from goal)"
    if not success and row["ever_success"]:
        cls += " [C_goal held earlier]"
    row["class"] = cls
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="sand", help="training | sand | unseen_rocks")
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0, help="batch b uses env seed seed + b")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="explicit env seeds (one batch each)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--ctrl", nargs="*", default=[], help="ScriptedCapturePolicy constructor parameters k=v")
    ap.add_argument("--policy", default=None, help="a trained policy's checkpoint (e.g. assets/policies/rockrl_ppo.pt) "
                    "instead of the scripted controller")
    ap.add_argument("--traces", action="store_true", help="also store the per-step traces in the json")
    ap.add_argument("--compare", nargs=2, metavar=("A.json", "B.json"), default=None,
                    help="no simulation: per-episode table of two saved runs over their common seeds")
    ap.add_argument("overrides", nargs="*", help="hydra overrides")
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    ov = [f"+scenario={args.scenario}", "device=cpu", f"sim.num_envs={args.envs}", *args.overrides]
    cfg = resolve_runtime(compose(ov))
    ctrl_kw = _parse_ctrl(args.ctrl)
    rows, traces = [], []
    seeds = args.seeds if args.seeds else [args.seed + b for b in range(args.batches)]
    args.batches = len(seeds)
    for b, seed in enumerate(seeds):
        t0 = time.time()
        trs = run_batch(cfg, seed, ctrl_kw, args.policy)
        surface_z = float(cfg.sim.bed.surface_z)
        for tr in trs:
            r = classify(tr, surface_z, float(cfg.task.delta_prox))
            rows.append(r)
            if args.traces:
                traces.append({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in tr.items()})
            print(f"seed {r['seed']} env {r['env']}: {r['class']}  (capture t={r['t_capture']}, lost t={r['t_lost']}, "
                  f"final dx {r['final_dx']:+.2f} dz {r['final_dz']:+.2f})", flush=True)
        print(f"batch {b} (seed {seed}): {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
        if args.out:
            save(args, ov, ctrl_kw, rows, traces, partial=b + 1 < args.batches)
    classes = tally(rows)
    n = len(rows)
    succ = sum(r["success"] for r in rows)
    print(f"\n{args.scenario} {args.policy or 'ctrl=' + str(ctrl_kw or 'default')}: {succ}/{n} success")
    print("| class | episodes |\n|---|---|")
    for c, k in sorted(classes.items(), key=lambda x: -x[1]):
        print(f"| {c} | {k} |")


def drag_stats(row: dict, tr: dict | None) -> tuple[int, float]:
    """(drag steps, rock x displacement during the drag, m: > 0 = pushed toward the machine). A policy has no
    phases: (-1, the rock's x displacement from the dig's start to its capture, or to the end if never captured)."""
    tg, tc = row["t_drag"], row["t_curl"]
    if tg < 0 and row["final_phase"] == "-":
        return -1, float(row["rock_dx_before_capture"])
    if tr is None or tg < 0 or tc < 0:
        return -1, math.nan
    return tc - tg, float(tr["rock"][tc][0] - tr["rock"][tg][0])


def compare(a_path: str, b_path: str) -> None:
    a, b = (json.loads(Path(p).read_text()) for p in (a_path, b_path))
    key = lambda r: (r["seed"], r["env"])  # noqa: E731
    ta = {key(r): t for r, t in zip(a["rows"], a["traces"] or [None] * len(a["rows"]))}
    tb = {key(r): t for r, t in zip(b["rows"], b["traces"] or [None] * len(b["rows"]))}
    rb = {key(r): r for r in b["rows"]}
    print("| seed/env | rock x0 [m] | A: class | A: drag steps, rock push [m] | A: curl/carry/first C_goal step | "
          "B: class | B: drag steps, rock push [m] | B: curl/carry/first C_goal step |\n|---|---|---|---|---|---|---|---|")
    na = nb = n = 0
    for ra in sorted(a["rows"], key=key):
        k = key(ra)
        if k not in rb:
            continue
        r2 = rb[k]
        n += 1
        na += ra["success"]
        nb += r2["success"]
        cells = []
        for r, t in ((ra, ta[k]), (r2, tb[k])):
            ds, push = drag_stats(r, t)
            cg = -1
            if t is not None and any(t["c_goal"]):
                cg = int(np.nonzero(np.asarray(t["c_goal"]))[0][0])
            cells += [r["class"], f"{ds}, {push:+.2f}", f"{r['t_curl']}/{r['t_carry']}/{cg}"]
        print(f"| {k[0]}/{k[1]} | {ra['rock_x0']:+.2f} | " + " | ".join(cells) + " |")
    print(f"\nA {a_path} ctrl={a['ctrl'] or 'default'}: {na}/{n};  B {b_path} ctrl={b['ctrl'] or 'default'}: {nb}/{n}")


def tally(rows):
    classes: dict[str, int] = {}
    for r in rows:
        classes[r["class"]] = classes.get(r["class"], 0) + 1
    return classes


def save(args, ov, ctrl_kw, rows, traces, partial=False):
    """The json (rewritten after every batch: a killed run keeps what it finished)."""
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"scenario": args.scenario, "overrides": ov, "ctrl": ctrl_kw, "policy": args.policy,
                                          "seeds": sorted({r["seed"] for r in rows}), "partial": partial,
                                          "envs_per_batch": args.envs, "episodes": len(rows),
                                          "successes": sum(r["success"] for r in rows), "classes": tally(rows),
                                          "rows": rows, "traces": traces}, indent=1))
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
