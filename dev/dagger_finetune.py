"""DAgger fine-tune of a trained policy towards the scripted controller, on the CPU or a GPU:
``python dev/dagger_finetune.py <checkpoint> <out.pt> [--rounds K] [--envs N] [hydra overrides ...]``.

Why: PPO with guidance from the early-curl controller is the fine-tune that shipped the policy
(dev/device_finetune.sh, GPU); this is its supervised part alone, cheap enough for the CPU: K DAgger rounds
towards cfg.teacher_policy (default rockrl.task.scripted.MemorylessCapturePolicy; with the stateful EarlyCurlCapturePolicy
as teacher, the policy collapsed within 3 rounds: RESULTS.md) (Ross et al. 2011) in the training
conditions (sand stays unseen), each one rollout of N envs x task.horizon steps in which the policy drives (its
deterministic mean) and the controller labels every visited state in shadow (rockrl.learn.demos.ShadowLabeller), then the
actor's mean refitted (MSE, rockrl.learn.demos.fit_actor) on all the labels so far, starting from the current weights, with
the log-std kept. The critic is not touched.

Measured (CPU, default fidelity, commit 64a8813 + this script: ``... assets/policies/rockrl_ppo.pt
outputs/dagger/dagger5.pt --rounds 5 --envs 8 randomization=material sim.sleep.enabled=true``, 9.5 min; the teacher
was then the stateful EarlyCurlCapturePolicy): the driving policy's success over each round's 8 episodes was 0.75,
1.00, 0.12, 0.00, 0.25, the label MSE before each refit 0.08, 0.47, 0.30, 0.13, 0.08. The supervised pull alone breaks
the policy. From round 2 on the refit no longer fits the labels (MSE 0.045-0.064 after it), as expected where the
controller's phase (approach, drag, curl, ...), which the observation does not hold, gives one observation different
labels: the refit averages them. PPO's advantages next to the guidance term (ppo.guidance, dev/device_finetune.sh)
are what choose among them. (That run set the mean log-std in all three dims, fixed since; its rollouts drive with the
mean, so its figures do not depend on it.)

Writes <out.pt>: the input checkpoint with the refitted policy weights and a ``dagger`` record (rounds, per-round
success of the driving policy, labelled steps, MSE, overrides). Evaluate it like any checkpoint, e.g.
``dev/sand_failures.py --policy <out.pt>`` or ``python -m rockrl.evaluate checkpoint=<out.pt>``.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
from tensordict import TensorDict

from rockrl.learn import demos
from rockrl.learn import ppo as P
from rockrl.util.checkpoint import load_checkpoint, save_checkpoint
from rockrl.config import compose, resolve_runtime, user_errors_exit
from rockrl.task.env import make_env
from rockrl.evaluate import policy_and_env


def main(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("out")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=20, help="passes over all labels per refit")
    ap.add_argument("--lr", type=float, default=1e-4, help="Adam, per refit")
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("overrides", nargs="*", help="hydra overrides of the rollout env (default: device=cpu)")
    args = ap.parse_intermixed_args(argv)
    ov = ["device=cpu", *args.overrides, f"sim.num_envs={args.envs}", "ppo.demo_init.rollouts=1"]
    cfg = resolve_runtime(compose(ov))
    device = torch.device(cfg.device)
    ckpt = load_checkpoint(args.checkpoint, map_location="cpu")
    base = make_env(cfg)
    env, actor = policy_and_env(base, args.checkpoint, ckpt, device)
    controller = demos.teacher_for(base, cfg)
    gen = torch.Generator().manual_seed(int(cfg.seed))
    obs_all, lab_all, rounds = [], [], []
    t0 = time.perf_counter()
    for k in range(args.rounds):
        env.set_seed(int(cfg.seed) + 31_337 * (k + 1))  # new episodes each round
        actor.eval()
        data, new_obs, new_lab = demos.dagger_rollout(env, actor, controller, cfg)
        obs_all.append(new_obs.to(device))
        lab_all.append(new_lab.to(device))
        obs, lab = torch.cat(obs_all), torch.cat(lab_all)
        with torch.no_grad():  # how far the driving policy was from the labels, before this refit
            loc = actor(TensorDict({P.OBS_KEY: obs_all[-1]}, batch_size=[obs_all[-1].shape[0]]))["loc"]
            gap = float(((loc - lab_all[-1]) ** 2).mean())
        actor.train()
        mse = demos.fit_actor(actor, obs, lab, P.OBS_KEY, args.epochs, args.batch, args.lr, None, gen)  # std kept
        rounds.append({"policy_success_rate": demos.success_rate(data), "labelled_steps": int(obs.shape[0]),
                       "mse_before_refit": gap, "mse_after_refit": mse, "wall_s": time.perf_counter() - t0})
        print(f"round {k + 1}: driving policy success {rounds[-1]['policy_success_rate']:.2f}, label MSE "
              f"{gap:.4f} -> {mse:.4f} on {obs.shape[0]} steps, {rounds[-1]['wall_s']:.0f} s", flush=True)
    env.close()
    out = dict(ckpt)
    out["policy"] = actor.state_dict()
    out["dagger"] = {"source": str(args.checkpoint), "overrides": ov, "rounds": rounds, "epochs": args.epochs,
                     "lr": args.lr, "batch": args.batch, "controller": str(cfg.teacher_policy or cfg.baseline_policy)}
    print(f"wrote {save_checkpoint(args.out, out)}")
    return 0


if __name__ == "__main__":
    with user_errors_exit():  # a bad checkpoint or override: one line, exit status 2
        raise SystemExit(main(sys.argv[1:]))
