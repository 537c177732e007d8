"""Warm start from demonstrations (rockrl.learn.demos): segmentation, returns, cloning, and the train hook."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from rockrl.learn import demos
from rockrl.learn import ppo as P
from rockrl.config import compose
from rockrl.util.errors import ConfigError
from rockrl.train import train


def test_episode_segments_and_discounted_returns():
    done = np.array([[0, 0, 1, 0, 1, 0],
                     [0, 0, 0, 0, 0, 1]], dtype=bool)
    # env 0: episodes 0..2 and 3..4 (step 5 starts an unfinished one); env 1: 0..5
    assert demos.episode_segments(done) == [(0, 0, 2), (0, 3, 4), (1, 0, 5)]
    g = demos.discounted_returns(np.array([1.0, 2.0, 3.0]), 0.5)
    np.testing.assert_allclose(g, [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0])


def _rollout(success_last: bool) -> TensorDict:
    """A fake [2, 4] rollout: env 0 one episode ending at step 3 (success as given), env 1 never done."""
    n, t = 2, 4
    done = torch.zeros(n, t, 1, dtype=torch.bool)
    done[0, 3] = True
    success = torch.zeros(n, t, 1, dtype=torch.bool)
    success[0, 3] = success_last
    obs = torch.arange(n * t * 17, dtype=torch.float32).reshape(n, t, 17)
    return TensorDict({"observation": obs, "action": torch.full((n, t, 3), 2.0),  # clipped to 1
                       "next": TensorDict({"reward": torch.ones(n, t, 1), "done": done,
                                           "episode": TensorDict({"success": success}, [n, t])}, [n, t])}, [n, t])


def test_dataset_filters_successes_and_clips_actions():
    ds = demos.demonstration_dataset(_rollout(True), gamma=0.5, reward_scale=2.0, success_only=True)
    assert (ds["episodes"], ds["successes"], ds["bc_from_successes"]) == (1, 1, True)
    assert ds["bc_obs"].shape == (4, 17) and np.all(ds["bc_act"] == 1.0)
    np.testing.assert_allclose(ds["value_return"], [2 * (1 + .5 + .25 + .125), 2 * (1 + .5 + .25), 2 * 1.5, 2.0])
    # no success: all complete episodes are cloned (the unfinished one of env 1 never is)
    ds = demos.demonstration_dataset(_rollout(False), gamma=0.5, reward_scale=1.0, success_only=True)
    assert (ds["successes"], ds["bc_from_successes"], ds["bc_obs"].shape[0]) == (0, False, 4)


def test_fit_actor_learns_the_demonstrated_mapping_and_sets_the_std():
    cfg = compose(["ppo=gpu", "device=cpu"])
    torch.manual_seed(0)
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    obs = torch.rand(2048, 17) * 2 - 1
    target = torch.tanh(obs[:, :3] * 1.5 - obs[:, 3:6])  # a smooth mapping an MLP can fit
    td = TensorDict({"observation": obs}, [2048])
    with torch.no_grad():
        before = float(((actor(td.clone())["loc"] - target) ** 2).mean())
    mse = demos.fit_actor(actor, obs, target, "observation", epochs=200, batch=512, lr=3e-3, log_std=-1.5,
                          gen=torch.Generator().manual_seed(0))
    with torch.no_grad():
        after = float(((actor(td.clone())["loc"] - target) ** 2).mean())
    assert before > 0.1 and after < 0.01 and mse < 0.01
    assert P.action_std(actor) == pytest.approx(np.exp(-1.5), rel=1e-6)


def test_fit_critic_explains_the_returns():
    cfg = compose(["ppo=gpu", "device=cpu"])
    torch.manual_seed(0)
    critic = P.make_critic(17, cfg.ppo, "cpu")
    obs = torch.rand(2048, 17) * 2 - 1
    ret = 10.0 * obs[:, 0] - 5.0 * obs[:, 1] ** 2
    ev = demos.fit_critic(critic, obs, ret, "observation", epochs=200, batch=512, lr=3e-3,
                          gen=torch.Generator().manual_seed(0))
    assert ev > 0.95


def test_train_warm_starts_from_the_scripted_controller(tmp_path):
    cfg = compose(["sim=ci", "device=cpu", "ppo=gpu", "sim.num_envs=2", "ppo.total_steps=64", "ppo.steps_per_env=32",
                   "ppo.demo_init.num_envs=2", "ppo.demo_init.dagger_rounds=0", "ppo.demo_init.epochs=100", "task.horizon=120",
                   "ppo.guidance.enabled=false",  # the recorder would also see the labels of the PPO states
                   "logger.plots=false", "logger.tensorboard=false", "logger.progress_bar=false"])
    seen = {}

    def recording_controller(env):  # the configured controller, with its demonstrations recorded
        from rockrl.task.scripted import ScriptedCapturePolicy

        pol = ScriptedCapturePolicy(env)

        def call(td):
            td = pol(td)
            seen.setdefault("obs", []).append(td["observation"].clone())
            seen.setdefault("act", []).append(td["action"].clone())
            return td
        return call

    import rockrl.learn.demos as D
    orig = D.load_callable
    D.load_callable = lambda path, key: recording_controller if key == "teacher_policy" else orig(path, key)
    try:
        summary = train(cfg, tmp_path / "run")
    finally:
        D.load_callable = orig
    stats = json.loads((tmp_path / "run" / "demo_init.json").read_text())
    assert stats["demo_episodes"] == 2 and stats["bc_transitions"] == 240
    clone = torch.load(tmp_path / "run" / "checkpoints" / "warm_start.pt", weights_only=False)
    assert (clone["frames"], clone["iteration"]) == (0, 0)  # the cloned policy, before any PPO update
    ckpt = torch.load(summary["checkpoint"], weights_only=False)
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    fresh = P.make_actor(17, 3, cfg.ppo, "cpu")
    actor.load_state_dict(ckpt["policy"])
    obs, act = torch.cat(seen["obs"]), torch.cat(seen["act"]).clamp(-1, 1)
    with torch.no_grad():
        err = float(((actor(TensorDict({"observation": obs}, [len(obs)]))["loc"] - act) ** 2).mean())
        err0 = float(((fresh(TensorDict({"observation": obs}, [len(obs)]))["loc"] - act) ** 2).mean())
    # one PPO iteration after the cloning: the policy still does what the controller did
    assert err < 0.25 * err0, (err, err0)
    assert P.action_std(actor) < 0.5  # exp(demo_init.log_std) after cloning, not the fresh policy's 1.0


def test_demo_init_rejects_memory_policies_and_bad_values(tmp_path):
    with pytest.raises(ConfigError, match="ppo.demo_init.num_envs"):
        train(compose(["sim=ci", "device=cpu", "ppo=gpu", "ppo.demo_init.num_envs=0"]), tmp_path / "a")
    with pytest.raises(ConfigError, match="ppo.demo_init.enabled"):
        train(compose(["sim=ci", "device=cpu", "ppo=gpu", "sim.num_envs=1", "ppo.frame_stack=2",
                       "ppo.total_steps=32", "logger.progress_bar=false"]), tmp_path / "b")


def test_shadow_labeller_drives_with_the_policy_and_labels_with_the_controller():
    cfg = compose(["ppo=gpu", "device=cpu"])
    torch.manual_seed(0)
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    with torch.no_grad():  # a policy whose mean saturates, so the clip is visible
        for p in actor.parameters():
            p.mul_(0).add_(torch.randn_like(p))

    def controller(td):
        td.set("action", torch.full((td.shape[0], 3), 0.5))
        return td

    obs = torch.rand(6, 17) * 2 - 1
    td = demos.ShadowLabeller(actor, controller)(TensorDict({"observation": obs}, [6]))
    with torch.no_grad():
        loc = actor(TensorDict({"observation": obs}, [6]))["loc"]
    assert torch.equal(td["expert_action"], torch.full((6, 3), 0.5))
    assert torch.allclose(td["action"], loc.clamp(-1, 1)) and (td["action"].abs() == 1).any()


def test_dagger_rounds_add_the_controllers_labels_of_the_policys_states(tmp_path):
    cfg = compose(["sim=ci", "device=cpu", "ppo=gpu", "sim.num_envs=2", "ppo.total_steps=64", "ppo.steps_per_env=32",
                   "ppo.demo_init.num_envs=2", "ppo.demo_init.dagger_rounds=2", "ppo.demo_init.epochs=5",
                   "task.horizon=30", "logger.plots=false", "logger.tensorboard=false", "logger.progress_bar=false"])
    train(cfg, tmp_path / "run")
    stats = json.loads((tmp_path / "run" / "demo_init.json").read_text())
    assert [r["labelled_steps"] for r in stats["dagger_rounds"]] == [60, 60]
    assert stats["bc_transitions"] == 60 + 2 * 60  # no success in 30 steps: all demo steps, then 2 x 60 labels


def test_guidance_coef_decays_linearly_and_is_zero_when_off():
    on = compose(["ppo=gpu", "ppo.guidance.enabled=true", "ppo.guidance.coef=2.0", "ppo.guidance.decay_steps=1000"]).ppo
    assert [demos.guidance_coef(on, f) for f in (0, 250, 1000, 5000)] == [2.0, 1.5, 0.0, 0.0]
    const = compose(["ppo=gpu", "ppo.guidance.enabled=true", "ppo.guidance.coef=0.5"]).ppo
    assert demos.guidance_coef(const, 10**9) == 0.5
    assert demos.guidance_coef(compose(["ppo=paper"]).ppo, 0) == 0.0  # off in the paper preset
    with pytest.raises(ConfigError, match="ppo.guidance.coef"):
        compose(["ppo=gpu", "ppo.guidance.coef=-1"])
    with pytest.raises(ConfigError, match="ppo.guidance.enabled"):
        compose(["ppo=gpu", "ppo.guidance.enabled=true", "ppo.policy=lstm"])


def test_expert_labels_follow_the_controller_and_the_term_pulls_the_policy_to_them():
    cfg = compose(["ppo=gpu", "device=cpu", "ppo.guidance.enabled=true"])
    torch.manual_seed(0)
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    target = torch.tensor([0.5, -0.25, 2.0])  # the label is clipped to the action range

    def controller(td):
        td.set("action", target.expand(td.shape[0], 3).clone())
        return td

    obs = torch.rand(64, 17) * 2 - 1
    td = TensorDictSequential(actor, demos.ExpertLabels(controller))(TensorDict({"observation": obs}, [64]))
    label = torch.tensor([0.5, -0.25, 1.0]).expand(64, 3)
    assert torch.equal(td["expert_action"], label)
    assert not torch.allclose(td["action"], label)  # the env still gets the actor's sample
    # the term is the Gaussian NLL of the labels with the std fixed: MSE / (2 std^2)
    P.set_log_std(actor, float(np.log(0.1)))
    with torch.no_grad():
        mse = float(((actor(TensorDict({"observation": obs}, [64]))["loc"] - label) ** 2).mean())
    before = float(demos.expert_loss(actor, td).detach())
    assert before == pytest.approx(mse / (2 * 0.1**2), rel=1e-5) and before > 10
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    for _ in range(100):
        loss = demos.expert_loss(actor, td)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(demos.expert_loss(actor, td).detach()) < 0.01 * before
    assert P.action_std(actor) == pytest.approx(0.1, rel=1e-6)  # the std gets no gradient from the term


def test_train_with_guidance_logs_the_term(tmp_path):
    cfg = compose(["sim=ci", "device=cpu", "ppo=gpu", "sim.num_envs=2", "ppo.total_steps=128", "ppo.steps_per_env=32",
                   "ppo.demo_init.enabled=false", "ppo.guidance.enabled=true", "ppo.guidance.coef=1.0",
                   "ppo.guidance.decay_steps=128", "task.horizon=30", "logger.plots=false", "logger.tensorboard=false",
                   "logger.progress_bar=false", "logger.log_interval=1"])
    train(cfg, tmp_path / "run")
    import csv

    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [float(r["guidance_coef"]) for r in rows] == [1.0, 0.5]
    assert all(float(r["loss_aux"]) > 0 for r in rows)


def test_dagger_finetune_script_refits_the_policy_only(tmp_path):
    """dev/dagger_finetune.py: one DAgger round (the shipped policy drives, the controller labels) refits the
    actor towards the labels (lower MSE after than before), keeps its log-std and leaves the critic as it was."""
    from rockrl.util.checkpoint import load_checkpoint
    from rockrl.evaluate import SHIPPED_POLICY
    from scripts_loader import load_script

    mod = load_script("dagger_finetune", "dev")
    src = SHIPPED_POLICY
    out = tmp_path / "dagger.pt"
    assert mod.main([str(src), str(out), "--rounds", "1", "--envs", "1", "--epochs", "30", "--lr", "1e-3",
                     "--batch", "16", "sim=ci", "task.horizon=40"]) == 0
    before, after = load_checkpoint(src, map_location="cpu"), load_checkpoint(out, map_location="cpu")
    (r,) = after["dagger"]["rounds"]
    assert r["labelled_steps"] == 40 and r["mse_after_refit"] < r["mse_before_refit"]
    changed = [k for k in before["policy"] if not torch.equal(before["policy"][k], after["policy"][k])]
    assert changed and all("state_independent_scale" not in k for k in changed)  # the mean moved, the std did not
    assert all(torch.equal(before["value"][k], after["value"][k]) for k in before["value"])


def test_teacher_is_the_memoryless_controller_unless_configured_otherwise():
    """ppo.demo_init and ppo.guidance learn from cfg.teacher_policy (default: the memoryless early-curl controller);
    null falls back to baseline_policy; a bad path is a one-line error naming the key."""
    from rockrl.task.env import make_env
    from rockrl.task.scripted import EarlyCurlCapturePolicy, MemorylessCapturePolicy

    cfg = compose(["sim=ci", "device=cpu"])
    env = make_env(cfg, num_envs=1, device="cpu")
    assert type(demos.teacher_for(env, cfg)) is MemorylessCapturePolicy
    assert type(demos.controller_for(env, cfg)) is EarlyCurlCapturePolicy  # the evaluation's baseline
    assert type(demos.teacher_for(env, compose(["sim=ci", "device=cpu", "teacher_policy=null"]))) is EarlyCurlCapturePolicy
    with pytest.raises(ConfigError, match="teacher_policy"):
        demos.teacher_for(env, compose(["sim=ci", "device=cpu", "teacher_policy=rockrl.task.scripted:NoSuchPolicy"]))
