"""Gymnasium / SB3 adapter and SB3 PPO training (CPU, sim=ci, 1-2 envs, short horizons)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rockrl.config import compose, resolve_runtime
from rockrl.task.env import EPISODE_KEYS, make_env
from rockrl.util.errors import ConfigError
from rockrl.learn.gym_adapter import RockCaptureGymEnv, RockCaptureVecEnv
from rockrl.train_sb3 import MODEL_FILE, sb3_ppo_kwargs, train_sb3

HORIZON = 6


@pytest.fixture(scope="module")
def batched_env():
    return make_env(compose(["sim=ci", f"task.horizon={HORIZON}"]), num_envs=2, device="cpu")


def _actions(steps: int, n: int, seed: int = 0) -> np.ndarray:
    return (2 * np.random.default_rng(seed).random((steps, n, 3)) - 1).astype(np.float32)


@pytest.mark.filterwarnings("ignore:.*alternative render modes")  # no render modes, no gymnasium.make spec
def test_env_checkers_pass_on_the_single_env():
    from gymnasium.utils.env_checker import check_env as gymnasium_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = RockCaptureGymEnv(compose(["sim=ci", "task.horizon=4", "device=cpu"]))
    assert env.observation_space.shape == (17,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (3,) and (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    gymnasium_check_env(env)  # includes reset(seed=...) and step determinism
    sb3_check_env(env, warn=True)
    obs, _ = env.reset(seed=5)
    for t in range(4):
        obs, reward, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        assert isinstance(reward, float) and not terminated
        assert truncated == (t == 3) and (("episode_info" in info) == truncated)
    assert info["episode_info"]["length"] == 4.0 and set(EPISODE_KEYS) <= set(info["episode_info"])
    with pytest.raises(ConfigError, match="^sim.num_envs:"):
        RockCaptureGymEnv(env=make_env(compose(["sim=ci"]), num_envs=2, device="cpu"))


def test_vec_env_matches_the_torchrl_rollout_and_auto_resets(batched_env):
    env, steps = batched_env, HORIZON + 3  # one auto-reset per env on the way
    actions = _actions(steps, 2)
    # the TorchRL way: step -> step_mdp -> maybe_reset
    env.set_seed(11)
    td = env.reset()
    ref_obs, ref_next, ref_reward, ref_done = [td["observation"].clone()], [], [], []
    for a in actions:
        td = env.step(td.set("action", torch.from_numpy(a)))
        ref_next.append(td["next", "observation"].clone())
        ref_reward.append(td["next", "reward"].reshape(-1).clone())
        ref_done.append(td["next", "done"].reshape(-1).clone())
        td = env.maybe_reset(env.step_mdp(td))
        ref_obs.append(td["observation"].clone())
    # the SB3 way, on the same env object and seed
    venv = RockCaptureVecEnv(env)
    assert venv.num_envs == 2 and venv.observation_space.shape == (17,) and venv.action_space.shape == (3,)
    venv.seed(11)
    obs = venv.reset()
    np.testing.assert_array_equal(obs, ref_obs[0].numpy())
    returns = np.zeros(2)
    for t, a in enumerate(actions):
        obs, reward, done, infos = venv.step(a)
        assert obs.dtype == np.float32 and reward.dtype == np.float32 and done.dtype == bool
        np.testing.assert_array_equal(reward, ref_reward[t].numpy())
        np.testing.assert_array_equal(done, ref_done[t].numpy())
        np.testing.assert_array_equal(obs, ref_obs[t + 1].numpy())  # the reset observation where done
        returns += reward
        for i in range(2):
            if not done[i]:
                assert infos[i] == {}
                continue
            info = infos[i]
            np.testing.assert_array_equal(info["terminal_observation"], ref_next[t][i].numpy())
            assert not np.array_equal(info["terminal_observation"], obs[i])
            assert info["TimeLimit.truncated"] is True  # time limit: SB3 bootstraps the value
            ep = info["episode_info"]
            assert set(EPISODE_KEYS) <= set(ep) and ep["length"] == HORIZON
            assert ep["return"] == pytest.approx(returns[i], rel=1e-5)
            assert info["episode"]["r"] == ep["return"] and info["episode"]["l"] == HORIZON
            returns[i] = 0.0
            assert int(env.step_count[i]) == 0  # the env row restarted
    assert done.sum() == 0 and int(env.step_count[0]) == steps - HORIZON
    assert venv.get_attr("horizon") == [HORIZON, HORIZON] and venv.env_is_wrapped(object) == [False, False]
    venv.env_method("set_goal_tolerance", 0.5)
    assert env.goal_tolerance == 0.5
    env.set_goal_tolerance(0.2)


def test_sb3_ppo_kwargs_map_the_paper_table():
    cfg = resolve_runtime(compose(["device=cpu", "sim.num_envs=4"]))
    kw = sb3_ppo_kwargs(cfg.ppo, 4)
    assert (kw["learning_rate"], kw["n_steps"], kw["batch_size"], kw["n_epochs"]) == (3e-4, 2048, 128, 4)
    assert (kw["gamma"], kw["gae_lambda"], kw["clip_range"], kw["ent_coef"]) == (0.99, 0.95, 0.2, 3e-4)
    assert (kw["vf_coef"], kw["max_grad_norm"], kw["normalize_advantage"]) == (0.5, 0.5, True)
    pk = kw["policy_kwargs"]
    assert pk["net_arch"] == {"pi": [128, 128], "vf": [128, 128]} and pk["activation_fn"] is torch.nn.Tanh
    assert (pk["log_std_init"], pk["ortho_init"]) == (0.0, True)
    lin = sb3_ppo_kwargs(resolve_runtime(compose(["device=cpu", "sim.num_envs=4", "ppo.lr_schedule=linear"])).ppo, 4)
    assert lin["learning_rate"](0.25) == pytest.approx(0.75e-4)


def test_short_sb3_ppo_run_saves_a_model_that_loads_and_predicts(tmp_path):
    from stable_baselines3 import PPO

    cfg = compose(["sim=ci", "device=cpu", "sim.num_envs=2", "task.horizon=40", "ppo.steps_per_env=64",
                   "ppo.total_steps=256", "ppo.minibatch_size=64", "logger.progress_bar=false", "logger.plots=false",
                   "logger.checkpoint_interval=1", "task.curriculum.enabled=true", "task.curriculum.steps=256"])
    tolerances = []

    def make_recording_env(c):  # the real env, recording the curriculum's calls
        env = make_env(c)
        set_tol = env.set_goal_tolerance
        env.set_goal_tolerance = lambda d: (tolerances.append(round(d, 6)), set_tol(d))
        return env

    out = train_sb3(cfg, tmp_path / "run", make_env=make_recording_env)
    run = tmp_path / "run"
    assert out["frames"] == 256 and out["iterations"] == 2 and out["episodes"] == 6  # 128 steps per env, 40 per episode: 3 each
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".")) == []  # no temp file left behind
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("iteration,frames")
    model = PPO.load(run / MODEL_FILE, device="cpu")
    assert model.n_steps == 64 and model.batch_size == 64
    obs = np.zeros((2, 17), np.float32)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2, 3) and np.isfinite(action).all() and (np.abs(action) <= 1).all()
    assert tolerances == [0.6, 0.4]  # curriculum at each rollout start: 0 and 128 of 256 steps
    assert (run / "tb").is_dir()


def test_train_sb3_bad_input_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match="^resume:"):
        train_sb3(compose(["sim=ci", "device=cpu", "resume=somewhere"]), tmp_path / "r")
    with pytest.raises(ConfigError, match="^scenario:"):
        train_sb3(compose(["sim=ci", "device=cpu", "scenario=all"]), tmp_path / "r")
    with pytest.raises(ConfigError, match="^ppo.std_mode:"):  # SB3's MlpPolicy has no state-dependent std
        train_sb3(compose(["sim=ci", "device=cpu", "ppo.std_mode=state"]), tmp_path / "r")
