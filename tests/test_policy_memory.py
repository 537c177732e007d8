"""Observation history (ppo.frame_stack) and the LSTM policy (ppo.policy=lstm).

Driven by the stand-in env of test_train_pipeline (same keys and shapes as RockCaptureEnv, fast on CPU).
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import set_recurrent_mode

from rockrl import evaluate as E
from rockrl.learn import ppo as P
from rockrl import train as T
from rockrl.util.checkpoint import load_checkpoint
from rockrl.config import compose, resolve_runtime
from rockrl.util.errors import ConfigError

try:
    from test_config import make_conf_copy
    from test_train_pipeline import FACTORY, SMALL, make_standin_env
except ImportError:
    from tests.test_config import make_conf_copy
    from tests.test_train_pipeline import FACTORY, SMALL, make_standin_env

LSTM = ["ppo.policy=lstm", "ppo.lstm_hidden_size=8", "ppo.lstm_seq_len=4", "ppo.hidden_sizes=[16]"]


@pytest.fixture(scope="module")
def conf_dir(tmp_path_factory):
    return make_conf_copy(tmp_path_factory.mktemp("conf") / "conf")


def test_frame_stack_is_filled_at_reset_and_shifts_each_step(conf_dir):
    cfg = resolve_runtime(compose([*SMALL, "ppo.frame_stack=3"], conf_dir))
    env = P.make_policy_env(make_standin_env(cfg), cfg.ppo)
    assert env.observation_spec[P.STACK_KEY].shape == (2, 51) and env.observation_spec["observation"].shape == (2, 17)
    collector = P.make_collector(env, P.make_actor(51, 3, cfg.ppo, "cpu"), 60, 60, "cpu")  # 30 steps: 3 episodes
    data = next(iter(collector))
    collector.shutdown()
    obs, stack = data["observation"], data[P.STACK_KEY]
    assert data["next", "done"][..., 0].nonzero()[:, 1].tolist() == [9, 19, 29] * 2  # episodes of 10 steps
    for e in range(2):
        for t in range(30):
            start = (t // 10) * 10  # the episode's reset step: older slots repeat the reset observation
            expected = torch.cat([obs[e, max(start, t - 2 + j)] for j in range(3)])  # oldest first
            assert torch.equal(stack[e, t], expected), (e, t)
    assert torch.equal(data["next", P.STACK_KEY][..., -17:], data["next", "observation"])

    # masked reset in the batched env (the collector's and evaluation's maybe_reset): env 0 ends its episode
    # and restarts with a stack of 3 x its reset observation, env 1 keeps its history
    td = env.reset()
    for _ in range(4):
        td = step_mdp(env.rand_step(td))
    kept = td[P.STACK_KEY][1].clone()
    ended = torch.tensor([[True], [False]])
    td.update({"done": ended, "truncated": ended.clone()})
    out = env.maybe_reset(td)
    assert torch.equal(out[P.STACK_KEY][0], out["observation"][0].repeat(3))
    assert torch.equal(out[P.STACK_KEY][1], kept) and not torch.equal(kept[:17], kept[-17:])


def test_lstm_state_is_reset_per_episode_and_replayed_exactly(conf_dir):
    cfg = resolve_runtime(compose([*SMALL, *LSTM], conf_dir))
    env = P.make_policy_env(make_standin_env(cfg), cfg.ppo)
    actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
    P.add_recurrent_primers(env, actor, critic)
    collector = P.make_collector(env, P.collection_policy(actor, critic, cfg.ppo), 40, 40, "cpu")
    data = next(iter(collector))  # [2 envs, 20 steps]: episodes start at steps 0 and 10
    collector.shutdown()
    init = data["is_init"][..., 0]
    assert init[:, [0, 10]].all() and int(init.sum()) == 4
    for key in ("actor_lstm_h", "critic_lstm_c"):  # the state is carried from step to step, zero at a reset
        carried = data[key][:, 1:][~init[:, 1:]]
        assert torch.equal(carried, data["next", key][:, :-1][~init[:, 1:]]) and carried.abs().sum() > 0
        assert torch.all(data[key][init] == 0)
    # the loss replays chunks of 4 steps (one straddles each episode start) in recurrent mode from the stored
    # state: it must reproduce what the policy and value nets computed step by step during collection
    chunks = data.reshape(10, 4)
    with torch.no_grad(), set_recurrent_mode(True):
        loc = actor.module[0](chunks.exclude("loc", "scale").clone())["loc"]
        value = critic(chunks.exclude("state_value").clone())["state_value"]
        cold = actor.module[0](chunks.exclude("loc", "scale", "actor_lstm_h", "actor_lstm_c").clone())["loc"]
    assert torch.allclose(loc, chunks["loc"], atol=1e-5) and torch.allclose(value, chunks["state_value"], atol=1e-5)
    assert not torch.allclose(cold, chunks["loc"], atol=1e-5)  # without the stored state the replay differs


@pytest.mark.parametrize("extra, obs_dim", [(["ppo.frame_stack=3"], 51), (LSTM, 17)], ids=["frame_stack", "lstm"])
def test_train_resume_evaluate(conf_dir, tmp_path, extra, obs_dim):
    run = tmp_path / "run"
    T.main(["--config-dir", str(conf_dir), *SMALL, *extra, f"hydra.run.dir={run}"])
    first = load_checkpoint(run)
    T.main(["--config-dir", str(conf_dir), f"resume={run}", "ppo.total_steps=200", f"hydra.run.dir={tmp_path / 'x'}"])
    ck = load_checkpoint(run)
    assert (first["frames"], ck["frames"], ck["iteration"]) == (120, 200, 5) and ck["obs_dim"] == obs_dim
    lstm = "ppo.policy=lstm" in extra
    weight = "module.0.module.0.lstm.weight_ih_l0" if lstm else "module.0.module.0.0.weight"
    assert ck["policy"][weight].shape[-1] == obs_dim and not torch.equal(ck["policy"][weight], first["policy"][weight])
    out = tmp_path / "eval"
    E.main(["--config-dir", str(conf_dir), f"checkpoint={run / 'checkpoints' / 'last.pt'}", "sim=ci", "device=cpu",
            "task.horizon=10", "episodes=4", f"env_factory={FACTORY}", f"hydra.run.dir={out}"])  # eval's ppo: the paper's
    s = json.loads((out / "eval.json").read_text())["scenarios"]["training"]
    assert s["episodes"] == 4 and math.isfinite(s["reward_mean"])
    # the evaluated policy is the checkpoint's: it reproduces the trained actor's deterministic actions
    env = E.policy_env(make_standin_env(resolve_runtime(compose([*SMALL, *extra], conf_dir))), ck)
    actor = E.load_policy(run, obs_dim, 3, "cpu")
    P.add_recurrent_primers(env, actor)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = actor(env.reset())
    assert td["action"].shape == (2, 3) and torch.equal(td["action"], td["loc"])


@pytest.mark.parametrize("override, key", [("ppo.frame_stack=0", "ppo.frame_stack"), ("ppo.policy=gru", "ppo.policy"),
                                           ("ppo.lstm_hidden_size=0", "ppo.lstm_hidden_size")])
def test_bad_memory_options_are_config_errors(conf_dir, override, key):
    with pytest.raises(ConfigError, match=key):
        compose([*SMALL, override], conf_dir)


def test_lstm_chunk_must_divide_the_rollout(conf_dir, tmp_path):
    cfg = compose([*SMALL, "ppo.policy=lstm", "ppo.lstm_seq_len=3"], conf_dir)  # 20 steps per env per rollout
    with pytest.raises(ConfigError, match="ppo.lstm_seq_len: must divide the rollout length per env"):
        T.train(cfg, tmp_path / "run")
