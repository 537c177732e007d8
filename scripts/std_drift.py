"""Where a state-dependent std goes in states whose return no action changes, with and without the entropy bonus.

``ppo=scratch`` (``ppo.std_mode=state``) trains on the tests' point-mass stand-in (tests/test_train_pipeline.py) with
an absorbing region added: a point farther than ``lost_m`` from its goal is put back after every step, so it stays
where it entered the region; from there on an action changes the return only through the action-rate term and that
one step's distance terms (the stand-in scores a step at the moved position, <= 0.05 m off, before it is put back).
That is the state of the excavator task after the rock is thrown. The third action moves nothing anywhere (the
stand-in's bucket). For each entropy coefficient and seed the script trains, then rolls the trained policy out
(sampling, as it trains) and prints the mean std per action in the states it visited: at the goal (C_goal's box), on
the way, and lost.

    python scripts/std_drift.py                                    # entropy 0.005 and 0, seeds 0-2 (~4 min, CPU)
    python scripts/std_drift.py entropy=[0.005] seeds=[0] iterations=60 ppo.max_std=1.5

``entropy=[...]``, ``seeds=[...]``, ``iterations=N`` (of 64 envs x 20 steps), ``lost_m=X``; any other ``key=value``
is an override of the training config. CPU only (the stand-in is torch on the CPU).
"""

from __future__ import annotations

import ast
import contextlib
import io
import logging
import sys
import tempfile
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.test_train_pipeline import PointMassCaptureEnv  # noqa: E402  (the stand-in lives with the tests)

from rockrl import evaluate as E  # noqa: E402
from rockrl import train as T  # noqa: E402
from rockrl.config import compose  # noqa: E402
from rockrl.learn import ppo as P  # noqa: E402
from rockrl.viz.plots import read_metrics  # noqa: E402


class LostRegionEnv(PointMassCaptureEnv):
    """The stand-in, with every point farther than ``LOST_M`` (m) from its goal put back after each step (module
    docstring): it stays there for the rest of its episode."""

    LOST_M = 0.7

    def _step(self, tensordict):
        lost = (self.pos - self.goal).norm(dim=-1) > self.LOST_M
        before = self.pos.clone()
        out = super()._step(tensordict)  # scored at the moved position; the lost points are then put back
        self.pos[lost] = before[lost]
        return out


def make_env(cfg):
    return LostRegionEnv(cfg)


def visited_std(checkpoint: Path, cfg, episodes: int = 4) -> dict:
    """Mean std per action (the Gaussian's scale) over the states a sampling rollout of the trained policy visits,
    split into at the goal / on the way / lost; and the share of steps that were lost."""
    actor = E.load_policy(checkpoint, 17, 3, "cpu")
    env = P.clip_env_actions(LostRegionEnv(cfg))
    env.set_seed(12345)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(episodes * int(cfg.task.horizon), actor, break_when_any_done=False)
    d = (td["raw", "rock_pos"] - td["raw", "goal"]).reshape(-1, 2)
    scale = td["scale"].reshape(-1, 3)
    lost = d.norm(dim=-1) > LostRegionEnv.LOST_M
    at_goal = (d.abs() < float(cfg.task.delta_prox)).all(-1)
    parts = {"at the goal": at_goal, "on the way": ~at_goal & ~lost, "lost": lost}
    out = {k: scale[m].mean(0).tolist() if m.any() else [float("nan")] * 3 for k, m in parts.items()}
    out["lost share"] = float(lost.float().mean())
    return out


def main(argv: list[str]) -> None:
    opts = {"entropy": [0.005, 0.0], "seeds": [0, 1, 2], "iterations": 150, "lost_m": 0.7}
    overrides = []
    for a in argv:
        key, _, value = a.partition("=")
        if key in opts:
            opts[key] = ast.literal_eval(value)
        else:
            overrides.append(a)
    LostRegionEnv.LOST_M = float(opts["lost_m"])
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    conf = ROOT / "conf"
    fmt = lambda v: "/".join(f"{x:.2f}" for x in v)  # noqa: E731
    print("| entropy_coef | seed | success | std at the goal (x/z/none) | on the way | lost | lost share |")
    print("|---|---|---|---|---|---|---|")
    for ent in opts["entropy"]:
        for seed in opts["seeds"]:
            torch.manual_seed(seed)
            cfg = compose(["ppo=scratch", "sim=ci", "device=cpu", "sim.num_envs=64", "task.horizon=40",
                           "ppo.steps_per_env=20", f"ppo.total_steps={64 * 20 * int(opts['iterations'])}",
                           "logger.progress_bar=false", "logger.plots=false", "logger.tensorboard=false",
                           "logger.episode_window=128", "logger.checkpoint_interval=100000",
                           f"env_factory={__name__}:make_env", f"ppo.entropy_coef={ent}", f"seed={seed}",
                           *overrides], conf)
            with tempfile.TemporaryDirectory() as tmp:
                with contextlib.redirect_stdout(io.StringIO()):  # the table only
                    T.train(cfg, Path(tmp) / "run")
                success = read_metrics(Path(tmp) / "run" / "metrics.csv")["success_rate"][-1]
                s = visited_std(Path(tmp) / "run" / "checkpoints" / "last.pt", cfg)
            print(f"| {ent} | {seed} | {float(success):.2f} | {fmt(s['at the goal'])} | {fmt(s['on the way'])} | "
                  f"{fmt(s['lost'])} | {s['lost share']:.2f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
