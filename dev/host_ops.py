"""The host side of one env step, counted: the torch ops that would launch a GPU kernel per control step in
RockCaptureEnv._step and in the whole step (actor + TorchRL's step_and_maybe_reset), with the world's own step
skipped, and their wall time. On a GPU every such op costs the host a launch (~5 us), so this count is the part of
``policy_host_ms_per_step`` (rockrl.bench) that the env's code decides; on the CPU it runs anywhere. Also counted:
the ops that make the host wait for the GPU (a tensor read as a Python number or bool, a boolean mask turned into
indices: SYNC_OPS), each of which drains the GPU's queue of launched work.

    python dev/host_ops.py [num_envs=256] [sim=ci] [policy=assets/policies/scratch_ppo.pt] [device=cpu]
"""
from __future__ import annotations

import sys
import time

# ops that launch no kernel: views, allocations (their fill is counted as fill_ / zero_), and wrappers whose copy
# is counted as copy_
NO_KERNEL = {"as_strided", "view", "reshape", "select", "slice", "split", "split_with_sizes", "narrow", "t",
             "transpose", "expand", "unsqueeze", "squeeze", "alias", "detach", "empty", "empty_strided", "empty_like",
             "to", "_to_copy", "clone", "resolve_conj", "resolve_neg", "_reshape_alias", "lift_fresh", "unbind",
             "linear", "zeros_like", "ones_like", "full_like", "result_type", "contiguous", "_unsafe_view", "chunk"}


# ops that need a result on the host before they return: on a GPU each one waits for every kernel launched before it
# (bool(t) and t.item() both reach _local_scalar_dense, counted once)
SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "unique", "_unique2", "nonzero_static"}


def kernel_ops(fn, steps: int = 20) -> tuple[float, dict]:
    """(ops per call, {op: per call}) of the torch ops of ``fn()`` that launch a kernel (torch.profiler); the
    SYNC_OPS among them are in the dict too."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            fn()
    ops = {e.key[6:]: e.count / steps for e in prof.key_averages()
           if e.key.startswith("aten::") and e.key[6:] not in NO_KERNEL}
    return sum(ops.values()), ops


def main(argv: list[str]) -> int:
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rockrl.bench import _world_step_replaced
    from rockrl.config import compose, resolve_runtime
    from rockrl.evaluate import policy_and_env, with_policy_observation
    from rockrl.task.env import make_env
    from rockrl.util.checkpoint import load_checkpoint

    args = dict(a.split("=", 1) for a in argv)
    n, sim = int(args.get("num_envs", 256)), args.get("sim", "ci")
    policy, device = args.get("policy", "assets/policies/scratch_ppo.pt"), args.get("device", "cpu")
    ckpt = load_checkpoint(policy)
    cfg = with_policy_observation(resolve_runtime(compose([f"device={device}", f"sim.num_envs={n}", f"sim={sim}"])),
                                  ckpt)
    base = make_env(cfg)
    env, actor = policy_and_env(base, policy, ckpt, torch.device(cfg.device))
    td = env.reset()

    def step():
        nonlocal td
        _, td = env.step_and_maybe_reset(actor(td))

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), \
            _world_step_replaced(base.world, lambda: None):
        for _ in range(5):
            step()
        action = actor(td.clone())
        env_ops, by_op = kernel_ops(lambda: base._step(action))
        all_ops, all_by_op = kernel_ops(step)
        t0 = time.perf_counter()
        for _ in range(100):
            step()
        ms = 10.0 * (time.perf_counter() - t0)
    print(f"{n} envs, sim={sim}, {device}: {env_ops:.0f} kernel ops per step in RockCaptureEnv._step, {all_ops:.0f} in "
          f"the whole step (actor + TorchRL); {ms:.2f} ms per step, the world's step skipped")
    print("  _step's most frequent: " + ", ".join(f"{k} {v:.0f}" for k, v in
                                                 sorted(by_op.items(), key=lambda x: -x[1])[:10]))
    syncs = lambda ops: {k: v for k, v in ops.items() if k in SYNC_OPS}  # noqa: E731
    for where, ops in (("RockCaptureEnv._step", syncs(by_op)), ("the whole step", syncs(all_by_op))):
        print(f"  host waits for the GPU per step in {where}: {sum(ops.values()):.1f}"
              + (" (" + ", ".join(f"{k} {v:.1f}" for k, v in sorted(ops.items())) + ")" if ops else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
