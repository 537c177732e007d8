"""Bitwise check of the whole dig: the shipped policy steps 2 envs for 150 control steps at ``sim=default`` on the
CPU (bucket, rock and soil all moving), and the SHA-256 of every state array is compared with a reference written
by an earlier commit. A refactor that claims "behaviour unchanged" must leave every digest equal.

    python dev/bitwise_dig.py write dev/reference/bitwise_dig.json    # record the reference (before a change)
    python dev/bitwise_dig.py check dev/reference/bitwise_dig.json    # compare (after it); exit 1 on a mismatch

Warp's CPU backend runs kernels on one thread, so the run is deterministic on one machine; a different CPU or
compiler can change the last bits of torch's matmuls, so write and check on the same machine.
"""
from __future__ import annotations

import hashlib
import json
import sys
import time

import numpy as np
import torch

STEPS = 150
NUM_ENVS = 2
OVERRIDES = ["sim=default", "device=cpu", f"sim.num_envs={NUM_ENVS}", "seed=7"]


def digest(a) -> str:
    a = np.ascontiguousarray(np.asarray(a))
    return hashlib.sha256(a.tobytes()).hexdigest()[:16] + f":{a.dtype}{list(a.shape)}"


def run() -> dict:
    from rockrl.config import compose, from_container
    from rockrl.evaluate import SHIPPED_POLICY, policy_and_env
    from rockrl.util.checkpoint import load_checkpoint
    from rockrl.config import load_callable
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.manual_seed(0)
    cfg = compose(OVERRIDES)
    make_env = load_callable(cfg.env_factory, "env_factory")
    base = make_env(cfg)
    ckpt = load_checkpoint(SHIPPED_POLICY, map_location="cpu")
    env, actor = policy_and_env(base, SHIPPED_POLICY, ckpt, "cpu")
    td = env.reset()
    per_step = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(STEPS):
            td = actor(td)
            td = env.step(td)
            per_step.append(digest(td["next", "observation"].numpy()) + " " + digest(td["next", "reward"].numpy()))
            td = env.step_mdp(td) if hasattr(env, "step_mdp") else td["next"]
    w = base.world
    st = w.soil.state_numpy()
    final = {f"soil.{k}": digest(v) for k, v in sorted(st.items())}
    final.update({
        "soil.tspring": digest(w.soil.nbr_tspring.numpy()), "soil.force": digest(w.soil.force.numpy()),
        "rock_pos": digest(w.rock_pos.numpy()), "rock_vel": digest(w.rock_vel.numpy()),
        "rock_omega": digest(w.rock_omega.numpy()), "observation": digest(td["observation"].numpy()),
    })
    moved = float(np.abs(td["observation"].numpy()).sum())
    return {"overrides": OVERRIDES, "steps": STEPS, "per_step": per_step, "final": final, "obs_abs_sum": moved}


def main() -> int:
    mode, path = sys.argv[1], sys.argv[2]
    t0 = time.time()
    out = run()
    print(f"bitwise_dig: {STEPS} steps in {time.time() - t0:.0f} s")
    if mode == "write":
        with open(path, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {path}")
        return 0
    ref = json.load(open(path))
    bad = [k for k in ref["final"] if ref["final"][k] != out["final"].get(k)]
    first = next((i for i, (a, b) in enumerate(zip(ref["per_step"], out["per_step"])) if a != b), None)
    if bad or first is not None:
        print(f"MISMATCH: first differing step {first}; final arrays differing: {bad}")
        return 1
    print(f"bitwise equal: {len(ref['final'])} final arrays and {len(ref['per_step'])} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
