"""Learning from scratch: separate gradient clipping, adaptive-KL lr, the energy term's readings,
potential-based shaping, per-term episode sums, staggered first episodes and the scratch preset (CPU, fast)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl.learn import ppo as P
from rockrl.config import compose, default_config, resolve_runtime
from rockrl.util.errors import ConfigError


def _paper_reward():
    from rockrl.task.reward import RewardParams

    return RewardParams.from_cfg(default_config().task)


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


@pytest.mark.parametrize("preset", ["paper", "scratch"])  # bounds loss off (paper) and on (scratch)
def test_the_entropy_is_logged_without_the_bonus_and_reads_as_torchrls(conf_dir, preset):
    """ppo.entropy_coef = 0: TorchRL's loss computes no entropy; ppo_update logs the Gaussian's closed-form entropy,
    which is what the loss reports with the bonus on (same policy, same batch), so runs with and without it compare."""
    logged = {}
    for coef in (0.005, 0.0):
        torch.manual_seed(0)
        cfg = resolve_runtime(compose([f"ppo={preset}", f"env_factory={STANDIN}", "device=cpu", "ppo.total_steps=256",
                                       "ppo.steps_per_env=1", "sim.num_envs=256", "ppo.minibatch_size=256",
                                       "ppo.num_minibatches=null", "ppo.epochs=1", f"ppo.entropy_coef={coef}",
                                       "ppo.lr_schedule=constant"],
                                      conf_dir))
        actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
        with torch.no_grad():
            P.set_log_std(actor, -0.7)  # not the init's 0: the entropy then depends on the std read
        loss, adv = P.make_loss(actor, critic, cfg.ppo)
        opt = torch.optim.SGD(loss.parameters(), lr=0.0)
        stats = P.ppo_update(_bandit_batch(actor), loss, adv, opt, P.make_minibatch_buffer(256, cfg.ppo, "cpu"),
                             cfg.ppo, 0.0)
        logged[coef] = float(stats["entropy"])
    expected = 3 * (0.5 * math.log(2 * math.pi * math.e) - 0.7)  # three actions at std exp(-0.7)
    assert logged[0.005] == pytest.approx(expected, rel=1e-5)
    assert logged[0.0] == pytest.approx(logged[0.005], rel=1e-6)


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
    # ppo.lr_bounds caps it: the same undershooting KL cannot raise the lr past the ceiling
    cfg = resolve_runtime(compose([*base, "ppo.lr=1e-4", "ppo.desired_kl=1.0", "ppo.lr_bounds=[1e-5,2e-4]"], conf_dir))
    actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
    loss, adv = P.make_loss(actor, critic, cfg.ppo)
    opt = P.make_optimizer(loss, cfg.ppo)
    stats = P.ppo_update(_bandit_batch(actor, 512), loss, adv, opt, P.make_minibatch_buffer(512, cfg.ppo, "cpu"),
                         cfg.ppo, 123.0)
    assert stats["lr"] == pytest.approx(2e-4)


# ---- the energy term's two readings ---------------------------------------------------------------------------


def test_energy_power_and_literal_readings_match_hand_calculation():
    from rockrl.task.reward import paper_reward

    rock, goal = torch.tensor([[-7.1, 1.45]]), torch.tensor([[-7.0, 1.5]])
    a, a_prev = torch.tensor([[0.5, -0.2, 1.0]]), torch.zeros(1, 3)
    f = torch.tensor([[880.0, -150.0, 40.0]])  # kN
    v_max = torch.tensor([0.3, 0.3, 0.2])  # m/s
    z = torch.zeros(1)
    literal = -((0.5 * 880) ** 2 + (0.2 * 150) ** 2 + (1.0 * 40) ** 2) / 120000.0
    power = -((0.5 * 0.3 * 880) ** 2 + (0.2 * 0.3 * 150) ** 2 + (1.0 * 0.2 * 40) ** 2) / 120000.0  # kW^2 / w3
    r_lit, t_lit, _ = paper_reward(rock, goal, a, a_prev, f, z, z, _paper_reward(), v_max)
    r_pow, t_pow, _ = paper_reward(rock, goal, a, a_prev, f, z, z, dataclasses.replace(_paper_reward(), energy="power"), v_max)
    assert t_lit["energy"].item() == pytest.approx(literal, rel=1e-6)
    assert t_pow["energy"].item() == pytest.approx(power, rel=1e-6)
    assert (r_pow - r_lit).item() == pytest.approx(power - literal, rel=1e-5)  # only the energy term differs
    # a full boom command holding ~880 kN: 6.5 per step literally, 0.58 as power (rockrl.task.reward's docstring)
    full = torch.tensor([[1.0, 0.0, 0.0]])
    assert -paper_reward(rock, goal, full, a_prev, f, z, z, _paper_reward(), v_max)[1]["energy"].item() == \
        pytest.approx(880**2 / 120000.0)
    with pytest.raises(ConfigError, match="^task.energy:"):
        paper_reward(rock, goal, a, a_prev, f, z, z, dataclasses.replace(_paper_reward(), energy="power"))  # power needs the speed limits


def test_centre_term_peaks_at_the_goal_and_vanishes_on_the_box_edge_and_outside():
    from rockrl.task.reward import centre_term, goal_condition

    p = dataclasses.replace(_paper_reward(), goal_centre_reward=4.0)  # delta_prox 0.2 m
    goal = torch.zeros(5, 2)
    rock = torch.tensor([[0.0, 0.0], [0.05, -0.1], [-0.15, 0.02], [0.1999, 0.0], [0.25, 0.0]])
    level = torch.zeros(5)
    c_goal = goal_condition(rock, goal, level, level, p.delta_prox, p.delta_tilt)
    term = centre_term(rock, goal, c_goal, p)
    # 4 (1 - max(|dx|, |dz|) / 0.2): the Chebyshev distance, C_proximity's box
    assert term.tolist() == pytest.approx([4.0, 4.0 * 0.5, 4.0 * 0.25, 4.0 * 0.0005, 0.0], abs=1e-5)
    tilted = goal_condition(rock, goal, torch.full((5,), 0.2), level, p.delta_prox, p.delta_tilt)
    assert centre_term(rock, goal, tilted, p).abs().max() == 0  # only with C_goal (the cabin level too)
    assert centre_term(rock, goal, c_goal, _paper_reward()).abs().max() == 0  # the paper: 0


def test_shaping_term_telescopes_with_discount():
    from rockrl.task.reward import ShapingParams

    g = torch.Generator().manual_seed(0)
    sh = ShapingParams(bucket_coef=1.5, goal_coef=0.5, gamma=0.9)
    pos = [(torch.rand(4, 2, generator=g) * 5, torch.rand(4, 2, generator=g) * 5) for _ in range(11)]  # (bucket, rock)
    goal = torch.tensor([[-7.0, 1.5]] * 4)
    phi = [sh.potential(b, r, goal) for b, r in pos]
    disc = sum(sh.gamma**t * sh.term(phi[t + 1], phi[t]) for t in range(10))
    torch.testing.assert_close(disc, sh.gamma**10 * phi[10] - phi[0])
    b, r = pos[0]
    torch.testing.assert_close(phi[0], -1.5 * (b - r).norm(dim=-1) - 0.5 * (r - goal).norm(dim=-1))


# ---- the real env: per-term sums, shaping, staggered first episodes ---------------------------------------------


def _real_env(overrides, n=3):
    from rockrl.task.env import make_env

    env = make_env(compose(["sim=ci", *overrides]), num_envs=n, device="cpu")
    env.set_seed(3)
    return env


PAPER_TERMS = ("distance_x", "distance_z", "energy", "action_rate", "tilt", "goal")


def test_episode_term_sums_add_up_to_the_return_and_the_shaping_telescopes():
    """task.energy=power, shaping with gamma 1 (its sum over an episode is Phi(s_T) - Phi(s_0)), a failure penalty,
    the centre term (with a goal box of 30 m, so that C_goal holds); two episodes per env (the potential restarts at
    each reset)."""
    env = _real_env(["task.horizon=5", "task.energy=power", "task.shaping.enabled=true", "task.shaping.goal_coef=0.5",
                     "task.shaping.gamma=1.0", "task.failure_penalty=2.0", "task.goal_centre_reward=3.0"])
    env.set_goal_tolerance(30.0)
    g = torch.Generator().manual_seed(1)
    td = env.reset()
    phi0 = env.shaping.potential(td["raw", "bucket_pos"], td["raw", "rock_pos"], td["raw", "goal"])
    rewards, shaping = torch.zeros(3), torch.zeros(3)
    episodes = 0
    for _ in range(10):
        td["action"] = torch.rand(3, 3, generator=g) * 2 - 1
        td = env.step(td)
        nxt = td["next"]
        rewards += nxt["reward"].reshape(3)
        shaping += nxt["reward_terms", "shaping"].reshape(3)
        done = nxt["done"].reshape(3)
        if done.any():
            assert done.all()  # horizon 5, no stagger: all envs together
            ep = nxt["episode"]
            col = lambda k: ep[k].reshape(3)  # noqa: E731
            terms = sum(col(f"term_{k}") for k in (*PAPER_TERMS, "failure", "shaping", "centre"))
            torch.testing.assert_close(terms, col("return"), rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(rewards, col("return"), rtol=1e-5, atol=1e-4)
            phi_T = env.shaping.potential(nxt["raw", "bucket_pos"], nxt["raw", "rock_pos"], nxt["raw", "goal"])
            torch.testing.assert_close(col("term_shaping"), phi_T - phi0, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(col("term_shaping"), shaping, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(col("term_energy"), col("term_energy_power"))  # the reward reads power
            assert (col("term_energy_literal") < col("term_energy_power")).all()  # v_max < 1 m/s: power costs less
            paper = col("return") - col("term_shaping") - col("term_failure") - col("term_centre")
            torch.testing.assert_close(col("return_paper"), paper, rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(col("return_paper_literal"), paper - col("term_energy_power")
                                       + col("term_energy_literal"), rtol=1e-5, atol=1e-4)
            assert (col("term_shaping") != 0).all() and (col("term_failure") <= 0).all()
            # the rock ~2-4 m from the goal, in a 30 m box: 3 (1 - d / 30) per step of the 5
            assert ((col("term_centre") > 5 * 3.0 * 0.8) & (col("term_centre") <= 5 * 3.0)).all()
            assert (col("staggered") == 0).all()
            episodes += 1
            rewards.zero_(), shaping.zero_()
        td = env.maybe_reset(env.step_mdp(td))
        if done.any():
            phi0 = env.shaping.potential(td["raw", "bucket_pos"], td["raw", "rock_pos"], td["raw", "goal"])
    assert episodes == 2


def test_staggered_first_episodes_end_at_different_steps_then_run_full_length():
    H, n = 6, 4
    env = _real_env([f"task.horizon={H}"], n=n)
    env.reset()
    draws = (env.goal.clone(), env.views["reset_rock_xy"].clone(), env.views["reset_bed_index"].clone())
    env.set_seed(3)
    env.stagger_first_episodes(torch.Generator().manual_seed(5))
    td = env.reset()
    # the paper's randomisation is untouched: the same first episodes (goals, rocks, beds) as without staggering
    for before, after in zip(draws, (env.goal, env.views["reset_rock_xy"], env.views["reset_bed_index"])):
        assert torch.equal(before, after)
    ends = {i: [] for i in range(n)}
    for t in range(1, 2 * H + 1):
        td["action"] = torch.zeros(n, 3)
        td = env.step(td)
        nxt = td["next"]
        for i in torch.nonzero(nxt["done"].reshape(n)).reshape(-1).tolist():
            ends[i].append((t, int(nxt["episode", "length"][i]), int(nxt["episode", "staggered"][i])))
        td = env.maybe_reset(env.step_mdp(td))
    first = [ends[i][0] for i in range(n)]
    assert len({t for t, _, _ in first}) > 1  # desynchronised
    for i in range(n):
        t1, length1, stag1 = ends[i][0]
        assert 1 <= t1 <= H and length1 == t1 and stag1 == (t1 != H)
        t2, length2, stag2 = ends[i][1]  # the next episode: full length, not flagged
        assert (t2 - t1, length2, stag2) == (H, H, 0)


# ---- the preset and its config keys ------------------------------------------------------------------------------


def test_scratch_preset_is_one_word_and_the_paper_presets_stay_the_papers(conf_dir):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    cfg = compose(["ppo=scratch"], conf_dir)
    p, t = cfg.ppo, cfg.task
    assert (p.name, t.name, t.energy, t.shaping.enabled) == ("scratch", "power", "power", True)
    assert not p.demo_init.enabled and not p.guidance.enabled  # nothing of the scripted controller
    assert (p.clip_grad, p.stagger_episodes, p.lr_schedule, p.desired_kl) == ("separate", True, "adaptive_kl", 0.01)
    assert list(p.lr_bounds) == [1e-5, 2e-3]  # below rsl_rl's 1e-2 (RESULTS.md, runs G-I); ppo=paper keeps it
    assert (p.steps_per_env, p.num_minibatches, p.epochs, p.gamma, p.gae_lambda) == (24, 4, 5, 0.995, 0.95)
    assert (p.log_std_init, p.max_grad_norm, list(p.hidden_sizes)) == (0.0, 1.0, [128, 128])
    assert (p.bounds_loss_coef, t.observation, p.std_mode) == (1.0, "relative", "state")
    with initialize_config_dir(str(conf_dir), version_base="1.3"):  # the run records task=power as its choice
        choices = hydra_compose("config", overrides=["ppo=scratch"], return_hydra_config=True).hydra.runtime.choices
    assert (choices["ppo"], choices["task"]) == ("scratch", "power")
    assert compose(["ppo=scratch", "task=paper"], conf_dir).task.energy == "literal"  # the command line wins
    for overrides in ([], ["ppo=gpu"], ["task=paper", "ppo=paper"]):
        c = compose(overrides, conf_dir)
        assert (c.task.name, c.task.energy, c.task.shaping.enabled) == ("paper", "literal", False)
        assert (c.ppo.clip_grad, c.ppo.stagger_episodes, c.ppo.clip_value) == ("joint", False, False)
        assert (c.ppo.bounds_loss_coef, c.task.observation, c.ppo.std_mode) == (0.0, "paper", "global")
        assert list(c.ppo.lr_bounds) == [1e-5, 1e-2]
    assert compose([], conf_dir).ppo.lr_schedule == "constant"


@pytest.mark.parametrize("override,key", [
    ("ppo.clip_grad=both", "ppo.clip_grad"), ("ppo.lr_schedule=cosine", "ppo.lr_schedule"),
    ("ppo.desired_kl=0", "ppo.desired_kl"), ("ppo.lr_bounds=[1e-3,1e-4]", "ppo.lr_bounds"), ("ppo.stagger_episodes=maybe", "ppo.stagger_episodes"),
    ("ppo.clip_value=abc", "ppo.clip_value"), ("ppo.bounds_loss_coef=-1", "ppo.bounds_loss_coef"),
    ("ppo.min_std=0", "ppo.min_std"), ("ppo.min_std=1.5", "ppo.min_std"), ("ppo.std_mode=foo", "ppo.std_mode"), ("task.goal_centre_reward=-1", "task.goal_centre_reward"), ("task.energy=kinetic", "task.energy"),
    ("task.shaping.bucket_coef=-1", "task.shaping.bucket_coef"), ("task.shaping.gamma=1.5", "task.shaping.gamma"),
    ("+task.shaping.foo=1", "task.shaping.foo")])
def test_new_keys_bad_values_are_one_line_errors_naming_the_key(conf_dir, override, key):
    with pytest.raises(ConfigError) as err:
        compose([override], conf_dir)
    msg = str(err.value)
    assert msg.startswith(key) and "\n" not in msg, msg


@pytest.mark.parametrize("std_mode", ["global", "state"])
def test_scratch_like_ppo_run_on_the_point_mass_learns(conf_dir, tmp_path, std_mode):
    """ppo=scratch (adaptive-KL lr, separate clipping, staggered first episodes) on the point-mass stand-in, 40
    iterations of 32 envs x 20 steps: the window's return and success rise; the staggered first episodes are not in
    the window; both networks' gradient norms and the policy's std are logged (with either ppo.std_mode)."""
    import csv

    from rockrl import train as T

    torch.manual_seed(0)
    cfg = compose(["ppo=scratch", "sim=ci", "device=cpu", "sim.num_envs=32", "task.horizon=20", "ppo.steps_per_env=20",
                   "ppo.total_steps=25600", "logger.progress_bar=false", "logger.plots=false",
                   "logger.tensorboard=false", "logger.episode_window=64", f"env_factory={STANDIN}",
                   f"ppo.std_mode={std_mode}"], conf_dir)
    T.train(cfg, tmp_path / "run")
    with open(tmp_path / "run" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 40
    # iteration 1 (20 steps = one horizon): the 32 first episodes all ended, but only unstaggered ones count
    assert int(rows[0]["episodes"]) < 8
    ret = [float(r["return_mean"]) for r in rows]
    success = [float(r["success_rate"]) for r in rows]
    assert sum(ret[-5:]) / 5 > sum(ret[2:7]) / 5 + 20.0, ret  # ~12 -> ~70 when written (+5 per step at the goal)
    assert success[-1] > success[4] + 0.3, success
    for r in rows:
        assert float(r["grad_norm_actor"]) > 0 and float(r["grad_norm_critic"]) > 0
        assert 1e-5 <= float(r["lr"]) <= 1e-2  # adaptive_kl's bounds
        assert 0.0 < float(r["action_std"]) < 2.0
        per_cylinder = [float(r[f"action_std_{c}"]) for c in ("boom", "arm", "bucket")]
        assert float(r["action_std"]) == pytest.approx(sum(per_cylinder) / 3, rel=1e-4)  # the mean of the three
        assert float(r["action_std_p90"]) >= min(per_cylinder)


def test_two_ranks_stay_in_sync_with_adaptive_kl_and_separate_clipping(tmp_path, conf_dir):
    """The adaptive lr reads a KL averaged over ranks (it rides on the gradients' all-reduce): the ranks keep one lr
    and bit-identical weights (gloo, CPU)."""
    from rockrl.learn import distributed as D
    from rockrl import train as T
    from rockrl.util.checkpoint import load_checkpoint

    run = tmp_path / "run"
    T.main(["--config-dir", str(conf_dir), "ppo=scratch", "sim=ci", "device=cpu", "sim.num_envs=4", "task.horizon=10",
            "ppo.steps_per_env=10", "ppo.total_steps=240", "logger.progress_bar=false", "logger.plots=false",
            f"env_factory={STANDIN}", "distributed=true", "distributed.nproc=2", f"hydra.run.dir={run}"])
    ck = load_checkpoint(run)
    assert (ck["iteration"], ck["world_size"]) == (3, 2)
    digests = ck["rank_param_digests"]
    assert digests[0] == digests[1] == D.parameter_digest(ck["policy"], ck["value"])
    assert ck["optimizer"]["param_groups"][0]["lr"] != 1e-3  # it did adapt


# ---- task.observation=relative --------------------------------------------------------------------------------


def test_relative_observation_appends_rock_to_goal_and_bucket_to_rock_in_metres():
    from rockrl.task.env import RELATIVE_RANGE, normalise_observation

    lo, hi = torch.zeros(17), torch.ones(17) * 10.0
    x = torch.full((2, 17), 5.0)
    x[0, 9:15] = torch.tensor([3.0, 2.0, 4.0, 1.0, 4.5, 0.2])  # bucket, rock, goal (x, z)
    x[1, 11] = 9.0  # rock 4 m from the goal in x: clipped
    out = normalise_observation(x, lo, hi, relative=True)
    assert out.shape == (2, 21)
    torch.testing.assert_close(out[:, :17], normalise_observation(x, lo, hi))  # the paper's entries unchanged
    torch.testing.assert_close(out[0, 17:], torch.tensor([-0.5, 0.8, -1.0, 1.0]) / RELATIVE_RANGE)
    assert out[1, 17] == 1.0  # (9 - 5) / 2 clipped to 1


def test_real_env_with_relative_observation_has_21_entries_the_controller_and_export_agree():
    from rockrl.export import DeployedController
    from rockrl.task.scripted import ScriptedCapturePolicy

    env = _real_env(["task.horizon=5", "task.observation=relative"], n=2)
    assert env.observation_spec["observation"].shape[-1] == 21
    td = env.reset()
    raw = td["raw"]
    torch.testing.assert_close(td["observation"][:, 17:19], ((raw["rock_pos"] - raw["goal"]) / 2.0).clamp(-1, 1))
    torch.testing.assert_close(td["observation"][:, 19:21], ((raw["bucket_pos"] - raw["rock_pos"]) / 2.0).clamp(-1, 1))
    x = torch.cat([raw[k] for k in ("q", "q_speed", "cylinder_force", "bucket_pos", "rock_pos", "goal", "pitch",
                                    "roll")], dim=-1)
    deployed = DeployedController(torch.nn.Identity(), env.obs_lo.numpy(), env.obs_hi.numpy(), [0.3, 0.3, 0.2],
                                  relative=True)
    torch.testing.assert_close(deployed.normalise(x), td["observation"])
    policy = ScriptedCapturePolicy(env)  # reads the paper's 17 entries of the longer observation
    assert policy(td)["action"].shape == (2, 3)
    with pytest.raises(ConfigError, match="task.observation"):
        _real_env(["task.observation=absolute"], n=1)


# ---- the bounds loss: a Gaussian mean past the clipped action range comes back --------------------------------

def test_bounds_loss_matches_hand_calculation():
    loc = torch.tensor([[1.5, -2.0, 0.3], [0.0, 1.1, -1.05]])
    # first row: (1.5 - 1.1)^2 + (2.0 - 1.1)^2 = 0.16 + 0.81; second row: nothing past 1.1
    assert float(P.bounds_loss(loc)) == pytest.approx((0.16 + 0.81) / 2)


def _saturated_arm_mean(conf_dir, coef, updates=8):
    """The actor's mean of action 1 after ``updates`` PPO iterations on the bandit (reward by action 0 alone), started
    with that mean at 2.5 (past the clipped range); and the first iteration's stats."""
    torch.manual_seed(0)
    cfg = resolve_runtime(compose([f"env_factory={STANDIN}", "device=cpu", "ppo.total_steps=512", "ppo.steps_per_env=1",
                                   "sim.num_envs=512", "ppo.minibatch_size=128", "ppo.epochs=2", "ppo.lr=1e-2",
                                   "ppo.entropy_coef=0", f"ppo.bounds_loss_coef={coef}"], conf_dir))
    actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
    head = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        head.bias[1] = 2.5
    loss, adv = P.make_loss(actor, critic, cfg.ppo)
    opt = P.make_optimizer(loss, cfg.ppo)
    first = None
    for _ in range(updates):
        stats = P.ppo_update(_bandit_batch(actor, 512), loss, adv, opt, P.make_minibatch_buffer(512, cfg.ppo, "cpu"),
                             cfg.ppo, 1e-2)
        first = first or stats
    with torch.no_grad():
        loc = actor.get_dist(TensorDict({"observation": torch.zeros(1, 17)}, [1])).mean
    return float(loc[0, 1]), first


def test_bounds_loss_brings_a_mean_stuck_past_the_action_bound_back(conf_dir):
    stuck, off = _saturated_arm_mean(conf_dir, 0.0)
    back, on = _saturated_arm_mean(conf_dir, 1.0)
    assert off["mean_beyond_bounds"] == pytest.approx(1 / 3) and on["mean_beyond_bounds"] == pytest.approx(1 / 3)
    assert "loss_bounds" not in off and on["loss_bounds"] > 1.0  # 1.0 x (2.5 - 1.1)^2 = 1.96 at the start
    assert stuck > 2.0  # nothing pulls it back: the reward does not depend on it
    assert back < 1.4  # pulled to near the soft bound (1.1), where samples on both sides of 1 differ again


@pytest.mark.parametrize("std_mode", ["global", "state"])
@pytest.mark.parametrize("min_std", [None, 0.1])
def test_min_std_floors_the_std_the_policy_samples_with(conf_dir, min_std, std_mode):
    """A learned std of 0.01 samples at 0.01, or at the floor ppo.min_std = 0.1; action_std reports the std sampled."""
    torch.manual_seed(0)
    extra = [] if min_std is None else [f"ppo.min_std={min_std}"]
    cfg = resolve_runtime(compose([f"env_factory={STANDIN}", "device=cpu", f"ppo.std_mode={std_mode}", *extra],
                                  conf_dir))
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    P.set_log_std(actor, math.log(0.01))
    expected = 0.01 if min_std is None else min_std
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict({"observation": torch.zeros(4096, 17)}, [4096]))
    assert P.action_std(actor, td) == pytest.approx(expected)
    assert td["scale"].min().item() == pytest.approx(expected)
    assert float((td["action"] - td["loc"]).std()) == pytest.approx(expected, rel=0.05)


# ---- ppo.std_mode: a learned log-std vector (global) or a log-std output of the policy network (state) ----------

OBS_A, OBS_B = torch.ones(1, 17), -torch.ones(1, 17)  # two far-apart (normalised) observations


def _actor(conf_dir, *overrides):
    torch.manual_seed(0)
    cfg = resolve_runtime(compose([f"env_factory={STANDIN}", "device=cpu", *overrides], conf_dir))
    return P.make_actor(17, 3, cfg.ppo, "cpu")


def _out_layer(actor) -> torch.nn.Linear:
    return [m for m in actor.modules() if isinstance(m, torch.nn.Linear)][-1]


def _scale(actor, obs):
    return actor.get_dist_params(TensorDict({"observation": obs}, [len(obs)]))["scale"]


def test_state_std_starts_at_log_std_init_everywhere_and_then_depends_on_the_observation(conf_dir):
    actor = _actor(conf_dir, "ppo.std_mode=state", "ppo.log_std_init=-0.5")
    with torch.no_grad():
        before = {k: _scale(actor, o) for k, o in (("A", OBS_A), ("B", OBS_B))}
    for v in before.values():  # a fresh policy explores as the global one does, wherever it is
        torch.testing.assert_close(v, torch.full((1, 3), math.exp(-0.5)))
    out = _out_layer(actor)
    assert out.out_features == 6  # loc and log-std
    # the mean half keeps the policy head's orthogonal init with gain 0.01 (rows of norm 0.01)
    torch.testing.assert_close(torch.linalg.vector_norm(out.weight[:3].detach(), dim=1), torch.full((3,), 0.01))
    # one SGD step on a loss that pays for a smaller std at A only: the std falls at A, and less (or not) at B
    opt = torch.optim.SGD(actor.parameters(), lr=0.1)
    opt.zero_grad()
    _scale(actor, OBS_A).log().sum().backward()
    opt.step()
    with torch.no_grad():
        drop = {k: before[k] - _scale(actor, o) for k, o in (("A", OBS_A), ("B", OBS_B))}
    assert (drop["A"] > 1e-3).all() and (drop["A"] > drop["B"] + 1e-3).all(), drop


def test_global_std_keeps_the_networks_parameters_and_checkpoint_keys(conf_dir):
    from rockrl.config import upgrade_saved, to_container

    mlp = [("module.0.module.0.0.weight", (128, 17)), ("module.0.module.0.0.bias", (128,)),
           ("module.0.module.0.2.weight", (128, 128)), ("module.0.module.0.2.bias", (128,))]
    shapes = lambda a: [(k, tuple(v.shape)) for k, v in a.state_dict().items()]  # noqa: E731
    default, named = _actor(conf_dir), _actor(conf_dir, "ppo.std_mode=global")
    assert shapes(default) == [*mlp, ("module.0.module.0.4.weight", (3, 128)), ("module.0.module.0.4.bias", (3,)),
                               ("module.0.module.1.state_independent_scale", (3,))]
    for (k, v), w in zip(default.state_dict().items(), named.state_dict().values()):
        assert torch.equal(v, w), k
    assert shapes(_actor(conf_dir, "ppo.std_mode=state")) == [
        *mlp, ("module.0.module.0.4.weight", (6, 128)), ("module.0.module.0.4.bias", (6,))]
    # a config saved before the option existed reads as global
    saved = to_container(compose([], conf_dir))
    del saved["ppo"]["std_mode"]
    assert upgrade_saved(saved)["ppo"]["std_mode"] == "global"


def test_state_std_below_the_floor_samples_at_the_floor_and_gets_no_gradient(conf_dir):
    actor = _actor(conf_dir, "ppo.std_mode=state", "ppo.min_std=0.3", f"ppo.log_std_init={math.log(0.1)}")
    obs = torch.cat([OBS_A, OBS_B, torch.zeros(1, 17)])
    scale = _scale(actor, obs)
    torch.testing.assert_close(scale, torch.full((3, 3), 0.3))
    scale.sum().backward()
    out = _out_layer(actor)
    assert not out.weight.grad[3:].any() and not out.bias.grad[3:].any()  # the log-std head's half


def test_set_log_std_sets_the_state_std_for_every_observation(conf_dir):
    actor = _actor(conf_dir, "ppo.std_mode=state")
    with torch.no_grad():  # a head that depends on the observation, as after training
        _out_layer(actor).weight[3:].normal_()
    P.set_log_std(actor, math.log(0.2))
    with torch.no_grad():
        torch.testing.assert_close(_scale(actor, torch.cat([OBS_A, OBS_B])), torch.full((2, 3), 0.2))


# ---- ppo.max_std: a smooth ceiling on the std ------------------------------------------------------------------

def test_ceiled_log_std_is_the_raw_one_below_the_ceiling_tends_to_it_above_and_keeps_a_gradient():
    log_max = math.log(1.5)
    raw = torch.tensor([log_max - 8.0, log_max - 3.0, log_max, log_max + 3.0, log_max + 30.0], requires_grad=True)
    out = P.ceiled_log_std(raw, log_max)
    assert (out[:-1] < log_max).all() and out[-1] <= log_max  # never above the ceiling (at it only in rounding)
    assert out[0].item() == pytest.approx(raw[0].item(), abs=1e-3)  # far below: the raw log-std
    assert out[-1].item() == pytest.approx(log_max, abs=1e-6)  # far above: the ceiling
    out.sum().backward()
    assert (raw.grad[:-1] > 1e-3).all()  # a gradient wherever the std is not pinned at the ceiling
    for value in (-3.0, -0.5, 0.0, 0.3):  # raw_log_std inverts it below the ceiling
        back = P.ceiled_log_std(torch.tensor(P.raw_log_std(value, log_max), dtype=torch.float64), log_max)
        assert back.item() == pytest.approx(value, abs=1e-9)
    assert P.ceiled_log_std(raw, None) is raw and P.raw_log_std(0.7, None) == 0.7


@pytest.mark.parametrize("std_mode", ["global", "state"])
def test_max_std_keeps_a_fresh_policy_at_log_std_init_and_the_entropy_bonus_under_the_ceiling(conf_dir, std_mode):
    """Entropy ascent alone (what the bonus does in a state whose return no action changes) raises the std without
    bound; under ppo.max_std = 1.5 it rises towards 1.5 and stays below it, for every observation. A fresh policy samples
    at exp(log_std_init) = 1 either way."""
    stds = {}
    for extra in ([], ["ppo.max_std=1.5"]):
        actor = _actor(conf_dir, f"ppo.std_mode={std_mode}", *extra)
        obs = torch.cat([OBS_A, OBS_B])
        with torch.no_grad():
            torch.testing.assert_close(_scale(actor, obs), torch.ones(2, 3))
        opt = torch.optim.SGD(actor.parameters(), lr=0.01)
        for _ in range(100):
            opt.zero_grad()
            (-_scale(actor, obs).log().sum()).backward()  # the Gaussian's entropy is sum(log std) + const
            opt.step()
        with torch.no_grad():
            stds[bool(extra)] = _scale(actor, obs)
    assert stds[False].min() > 3.0  # no ceiling: it keeps growing
    assert stds[True].max() < 1.5 and stds[True].min() > 1.1  # it rose, towards the ceiling and not beyond it
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict({"observation": torch.zeros(8, 17)}, [8]))
    assert P.action_std(actor, td) < 1.5


@pytest.mark.parametrize("std_mode", ["global", "state"])
def test_set_log_std_under_the_ceiling_sets_the_std_it_names(conf_dir, std_mode):
    actor = _actor(conf_dir, f"ppo.std_mode={std_mode}", "ppo.max_std=2.0")
    for std, expected in ((0.2, 0.2), (1.0, 1.0), (5.0, 2.0)):  # at or above the ceiling: the ceiling
        P.set_log_std(actor, math.log(std))
        with torch.no_grad():
            torch.testing.assert_close(_scale(actor, torch.cat([OBS_A, OBS_B])), torch.full((2, 3), expected))


def test_max_std_at_or_below_the_fresh_policys_std_is_a_one_line_error(conf_dir):
    for bad in ("ppo.max_std=1.0", "ppo.max_std=0.5"):  # exp(log_std_init) = 1: a fresh policy could not start there
        with pytest.raises(ConfigError, match="ppo.max_std"):
            resolve_runtime(compose([f"env_factory={STANDIN}", "device=cpu", bad], conf_dir))


def test_action_std_spread_reports_the_tail_and_the_std_per_cylinder(conf_dir):
    """The std sampled in a rollout: 9 of 10 steps at 0.2, one at 2.0 on the bucket only: the mean hides it (0.26),
    the 90th percentile and the bucket's mean show it. A global std: its vector."""
    actor = _actor(conf_dir, "ppo.std_mode=state")
    scale = torch.full((10, 3), 0.2)
    scale[0, 2] = 2.0
    data = TensorDict({"scale": scale.view(5, 2, 3)}, [5, 2])  # (envs, steps) as a collector's batch
    assert P.action_std(actor, data) == pytest.approx(0.26)
    spread = P.action_std_spread(actor, data)
    assert spread["mean"] == pytest.approx(0.26)
    assert spread["per_dim"] == pytest.approx([0.2, 0.2, 0.38])
    assert spread["p90"] == pytest.approx(0.2) and P.action_std_spread(actor)["per_dim"] == []
    data = TensorDict({"scale": torch.full((30, 3), 0.2)}, [30])
    data["scale"][:4, 1] = 2.0  # 4 of 90 pairs at 2.0: above the 90th percentile's rank
    assert P.action_std_spread(actor, data)["p90"] == pytest.approx(0.2)
    data["scale"][:10, 1] = 2.0  # 10 of 90: at it
    assert P.action_std_spread(actor, data)["p90"] == pytest.approx(2.0)
    glob = _actor(conf_dir, "ppo.std_mode=global")
    P.set_log_std(glob, math.log(0.5))
    assert P.action_std_spread(glob) == {"mean": pytest.approx(0.5), "p90": pytest.approx(0.5),
                                         "per_dim": pytest.approx([0.5] * 3)}


@pytest.mark.parametrize("std_mode", ["global", "state"])
def test_without_a_ceiling_the_heads_are_tensordicts_bit_for_bit(std_mode):
    """ppo.max_std null: the scale and the gradient on the log-std equal tensordict's own heads' exactly (the same
    ops in the same order: a trained run's numbers do not move)."""
    from tensordict.nn import AddStateIndependentNormalScale, NormalParamExtractor

    torch.manual_seed(0)
    if std_mode == "global":
        ours = P.GlobalNormalScale(3, -0.3, 1e-4)
        theirs = AddStateIndependentNormalScale(3, scale_mapping="exp", init_value=-0.3, scale_lb=1e-4)
        inp = [torch.randn(4096, 3)]
    else:
        ours, theirs = P.StateNormalParams(1e-4), NormalParamExtractor(scale_mapping="exp", scale_lb=1e-4)
        raw = torch.randn(4096, 6)
        inp = [raw.clone().requires_grad_(), raw.clone().requires_grad_()]
    weights = torch.randn(4096, 3)  # a loss whose gradient differs per row, summed over the batch
    outs = []
    for k, head in enumerate((ours, theirs)):
        x = inp[k] if std_mode == "state" else inp[0]
        _, scale = head(x)
        (scale * weights).sum().backward()
        grad = head.state_independent_scale.grad if std_mode == "global" else x.grad
        outs.append((scale.detach(), grad))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])
