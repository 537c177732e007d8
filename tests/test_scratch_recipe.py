"""Learning from scratch (issue 33): separate gradient clipping, adaptive-KL lr, the energy term's readings,
potential-based shaping, per-term episode sums, staggered first episodes and the scratch preset (CPU, fast)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl import ppo as P
from rockrl.config import compose, resolve_runtime
from rockrl.errors import ConfigError

try:  # tests/ is on sys.path under pytest
    from test_config import make_conf_copy
except ImportError:
    from tests.test_config import make_conf_copy

STANDIN = "tests.test_train_pipeline:make_standin_env"


@pytest.fixture(scope="module")
def conf_dir(tmp_path_factory):
    return make_conf_copy(tmp_path_factory.mktemp("conf") / "conf")


def _bandit_batch(actor, n=256, reward_scale=1.0):
    """A one-step bandit rollout [n, 1]: reward +-1 by the sign of action[0], times ``reward_scale``."""
    obs = torch.zeros(n, 1, 17)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict({"observation": obs}, [n, 1]))
    reward = torch.where(td["action"][..., :1] > 0, 1.0, -1.0) * reward_scale
    ones = torch.ones(n, 1, 1, dtype=torch.bool)
    td["next"] = TensorDict({"observation": obs, "reward": reward, "done": ones, "terminated": ones,
                             "truncated": ~ones}, [n, 1])
    return td


def _one_sgd_update(conf_dir, clip_grad, reward_scale):
    """One minibatch, one epoch, plain SGD (step = lr x clipped gradient): returns (actor step norm, stats)."""
    torch.manual_seed(0)
    cfg = resolve_runtime(compose([f"env_factory={STANDIN}", "device=cpu", "ppo.total_steps=256",
                                   "ppo.steps_per_env=1", "sim.num_envs=256", "ppo.minibatch_size=256", "ppo.epochs=1",
                                   "ppo.entropy_coef=0", f"ppo.clip_grad={clip_grad}"], conf_dir))
    actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
    loss, adv = P.make_loss(actor, critic, cfg.ppo)
    opt = torch.optim.SGD(loss.parameters(), lr=1.0)
    td = _bandit_batch(actor, reward_scale=reward_scale)
    before = [p.detach().clone() for p in actor.parameters()]
    stats = P.ppo_update(td, loss, adv, opt, P.make_minibatch_buffer(256, cfg.ppo, "cpu"), cfg.ppo, 1.0)
    step = math.sqrt(sum(float(((p.detach() - b) ** 2).sum()) for p, b in zip(actor.parameters(), before)))
    return step, stats


def test_separate_clipping_leaves_the_actor_step_unshrunk_by_a_large_critic_gradient(conf_dir):
    # rewards of 1e4: the critic's gradient (MSE to targets of 1e4 from a head at ~0) is ~1e4 x the actor's
    step_sep, sep = _one_sgd_update(conf_dir, "separate", 1e4)
    step_joint, joint = _one_sgd_update(conf_dir, "joint", 1e4)
    max_norm = 0.5
    assert sep["grad_norm_critic"] > 1e3 * sep["grad_norm_actor"] > 0  # the case: a dominant critic gradient
    # pre-clip norms are the same either way (same seed, same batch), and they make up the joint norm
    assert sep["grad_norm_actor"] == pytest.approx(joint["grad_norm_actor"], rel=1e-5)
    assert joint["grad_norm"] == pytest.approx(math.hypot(joint["grad_norm_actor"], joint["grad_norm_critic"]), rel=1e-4)
    # separate: the actor steps by its own gradient clipped to max_grad_norm only (SGD, lr 1)
    assert step_sep == pytest.approx(min(sep["grad_norm_actor"], max_norm), rel=1e-3)
    # joint: the same step is shrunk by max_grad_norm / joint norm
    assert step_joint == pytest.approx(sep["grad_norm_actor"] * max_norm / joint["grad_norm"], rel=1e-3)
    assert step_joint < 1e-2 * step_sep


def test_adaptive_kl_lowers_the_lr_when_the_kl_overshoots_and_raises_it_when_it_undershoots(conf_dir):
    torch.manual_seed(0)
    base = [f"env_factory={STANDIN}", "device=cpu", "ppo.total_steps=512", "ppo.steps_per_env=1", "sim.num_envs=512",
            "ppo.minibatch_size=128", "ppo.lr_schedule=adaptive_kl", "ppo.epochs=2"]
    lrs = {}
    for name, lr, kl in (("big", 5e-2, 1e-4), ("small", 1e-4, 1.0)):  # lr 5e-2: KL far above 1e-4; 1e-4: far below 1
        cfg = resolve_runtime(compose([*base, f"ppo.lr={lr}", f"ppo.desired_kl={kl}"], conf_dir))
        actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
        loss, adv = P.make_loss(actor, critic, cfg.ppo)
        opt = P.make_optimizer(loss, cfg.ppo)
        stats = P.ppo_update(_bandit_batch(actor, 512), loss, adv, opt, P.make_minibatch_buffer(512, cfg.ppo, "cpu"),
                             cfg.ppo, 123.0)  # the lr argument is ignored: the optimizer's own lr adapts
        lrs[name] = (stats["lr"], opt.param_groups[0]["lr"])
    assert lrs["big"][0] == lrs["big"][1] < 5e-2 / 1.5  # lowered (the first minibatch has KL 0: no raise)
    # raised after (nearly) every one of the 8 minibatches but the first (KL exactly 0 there: no raise, as rsl_rl)
    assert lrs["small"][0] == lrs["small"][1] >= 1e-4 * 1.5**5
