"""End to end: rockrl.train / rockrl.evaluate (CLI in-process), resume, interrupts, PPO wiring.

The real RockCaptureEnv is slow on CPU, so these tests drive the pipeline through its env_factory
hook with a stand-in (PointMassCaptureEnv, defined here and nowhere in rockrl/) that has the same
keys, shapes and per-episode info as the env contract. ``test_real_env_smoke`` runs the real env
with sim=ci once rockrl.task.env and its configs are present.
"""

from __future__ import annotations

import csv
import importlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from rockrl import evaluate as E
from rockrl.learn import ppo as P
from rockrl import train as T
from rockrl.util.checkpoint import load_checkpoint, save_checkpoint
from rockrl.config import compose, load_callable, resolve_runtime, validate
from rockrl.util.errors import CheckpointError, ConfigError

try:  # tests/ is on sys.path under pytest; imported as tests.test_train_pipeline by env_factory otherwise
    from test_config import make_conf_copy
except ImportError:
    from tests.test_config import make_conf_copy

FACTORY = "tests.test_train_pipeline:make_standin_env"
SMALL = ["sim=ci", "device=cpu", "task.horizon=10", "ppo.steps_per_env=20", "ppo.minibatch_size=20",
         "ppo.total_steps=120", "logger.progress_bar=false", "logger.checkpoint_interval=2", f"env_factory={FACTORY}"]
# 2 envs x 20 steps = 40 frames per iteration, 3 iterations, 4 epochs x 2 minibatches each


# ---- stand-in env (test-only): same keys/shapes as the RockCaptureEnv contract ------------------


class PointMassCaptureEnv(EnvBase):
    """Batched point-mass goal reaching with RockCaptureEnv's keys, shapes and episode info.

    The "rock" moves in x-z with velocity = action[:2] * speed; it starts within 0.6 m of the goal, so
    short episodes (task.horizon ~ 20) can succeed. Reward = -(dx^2)/w1 - (dz^2)/w2 + goal_reward*C_goal.
    """

    SPEED = 3.0  # m/s per unit action, so a 20-step (1/3 s) episode covers ~1 m

    def __init__(self, cfg):
        n = int(cfg.sim.num_envs)
        dev = torch.device(str(cfg.device))  # resolved by resolve_runtime before the env is made
        super().__init__(device=dev, batch_size=[n])
        self.cfg = cfg
        self.n = n
        self.dt = 1.0 / float(cfg.sim.control_hz)
        self.horizon = int(cfg.task.horizon)
        self.goal_mean = torch.tensor(list(cfg.randomization.goal_mean), device=dev)
        self.action_scale = torch.tensor(list(cfg.task.action_scale), device=dev)
        self.rng = torch.Generator(device=dev).manual_seed(0)
        self.pos = torch.zeros(n, 2, device=dev)
        self.goal = torch.zeros(n, 2, device=dev)
        self.t = torch.zeros(n, dtype=torch.long, device=dev)
        self.ret = torch.zeros(n, device=dev)
        self.ever = torch.zeros(n, dtype=torch.bool, device=dev)
        self.first_goal_t = torch.full((n,), float("nan"), device=dev)
        self.prev_action = torch.zeros(n, 3, device=dev)
        self.limit = torch.full((n,), self.horizon, dtype=torch.long, device=dev)  # step at which an episode is cut
        self.stagger_gen = None
        ep = Composite(
            success=Binary(n=1, shape=(n, 1), dtype=torch.bool), ever_success=Binary(n=1, shape=(n, 1), dtype=torch.bool),
            rock_thrown=Binary(n=1, shape=(n, 1), dtype=torch.bool), staggered=Binary(n=1, shape=(n, 1), dtype=torch.bool),
            **{k: Unbounded(shape=(n, 1)) for k in ("return", "length", "time_to_goal", "max_tilt", "energy")},
            shape=(n,))
        raw = Composite(rock_pos=Unbounded(shape=(n, 2)), bucket_pos=Unbounded(shape=(n, 2)), goal=Unbounded(shape=(n, 2)),
                        q_speed=Unbounded(shape=(n, 3)), pitch=Unbounded(shape=(n, 1)), roll=Unbounded(shape=(n, 1)),
                        shape=(n,))
        self.observation_spec = Composite(observation=Bounded(-1.0, 1.0, shape=(n, 17)), episode=ep, raw=raw, shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 3))
        self.reward_spec = Unbounded(shape=(n, 1))
        self.done_spec = Composite(done=Binary(n=1, shape=(n, 1), dtype=torch.bool),
                                   terminated=Binary(n=1, shape=(n, 1), dtype=torch.bool),
                                   truncated=Binary(n=1, shape=(n, 1), dtype=torch.bool), shape=(n,))

    def _set_seed(self, seed):
        self.rng.manual_seed(int(seed))

    def stagger_first_episodes(self, generator=None):
        """As RockCaptureEnv's: the next reset cuts each env's episode at a uniform step in [1, horizon]."""
        self.stagger_gen = generator if generator is not None else torch.Generator().manual_seed(0)

    def _obs(self, episode=None):
        dev = self.device
        obs = torch.zeros(self.n, 17, device=dev)
        obs[:, 0:2] = ((self.pos - self.goal_mean) / 2.0).clamp(-1, 1)
        obs[:, 2:4] = ((self.goal - self.goal_mean) / 2.0).clamp(-1, 1)
        obs[:, 4:7] = self.prev_action
        z1 = torch.zeros(self.n, 1, device=dev)
        td = TensorDict({
            "observation": obs,
            "raw": {"rock_pos": self.pos.clone(), "bucket_pos": self.pos.clone() + torch.tensor([0.3, 0.2], device=dev),
                    "goal": self.goal.clone(), "q_speed": self.prev_action * self.action_scale,
                    "pitch": z1.clone(), "roll": z1.clone()},
            "episode": episode if episode is not None else {
                "success": z1.bool(), "ever_success": z1.bool(), "rock_thrown": z1.bool(), "staggered": z1.bool(),
                "return": z1.clone(),
                "length": z1.clone(), "time_to_goal": z1.clone(), "max_tilt": z1.clone(), "energy": z1.clone()},
        }, batch_size=[self.n], device=dev)
        return td

    def _reset(self, tensordict):
        dev = self.device
        mask = torch.ones(self.n, dtype=torch.bool, device=dev)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.n)
        k = int(mask.sum())
        self.goal[mask] = self.goal_mean + 0.1 * torch.randn(k, 2, generator=self.rng, device=dev)
        self.pos[mask] = self.goal[mask] + (torch.rand(k, 2, generator=self.rng, device=dev) - 0.5) * 1.2
        self.t[mask] = 0
        self.ret[mask] = 0
        self.ever[mask] = False
        self.first_goal_t[mask] = float("nan")
        self.prev_action[mask] = 0
        self.limit[mask] = self.horizon
        if self.stagger_gen is not None:
            limit = torch.randint(1, self.horizon + 1, (self.n,), generator=self.stagger_gen)
            self.limit[mask] = limit.to(dev)[mask]
            self.stagger_gen = None
        td = self._obs()
        false = torch.zeros(self.n, 1, dtype=torch.bool, device=dev)
        td.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return td

    def _step(self, tensordict):
        a = tensordict["action"].clamp(-1, 1)
        assert torch.all(tensordict["action"].abs() <= 1.0), "actions must arrive clipped to [-1,1]"
        self.pos = self.pos + a[:, :2] * self.SPEED * self.dt
        self.t += 1
        d = self.pos - self.goal
        task = self.cfg.task
        c_goal = (d.abs() < task.delta_prox).all(-1)
        reward = -(d[:, 0] ** 2) / task.w1 - d[:, 1] ** 2 / task.w2 + task.goal_reward * c_goal.float()
        reward = reward - ((a - self.prev_action) ** 2).sum(-1) / task.w4
        self.prev_action = a.clone()
        self.ret += reward
        newly = c_goal & ~self.ever
        self.first_goal_t[newly] = self.t[newly].float() * self.dt
        self.ever |= c_goal
        truncated = (self.t >= self.limit) | (self.pos[:, 0] < task.x_truncate)
        episode = {"success": (c_goal & truncated)[:, None], "ever_success": self.ever[:, None].clone(),
                   "rock_thrown": torch.zeros_like(c_goal)[:, None], "staggered": (self.limit != self.horizon)[:, None],
                   "return": self.ret[:, None].clone(),
                   "length": self.t[:, None].float(), "time_to_goal": self.first_goal_t[:, None].clone(),
                   "max_tilt": torch.zeros_like(reward)[:, None], "energy": torch.zeros_like(reward)[:, None]}
        td = self._obs(episode)
        td.update({"reward": reward[:, None], "done": truncated[:, None].clone(),
                   "terminated": torch.zeros_like(truncated)[:, None], "truncated": truncated[:, None].clone()})
        return td


def make_standin_env(cfg):
    return PointMassCaptureEnv(cfg)


class GoalSeekingPolicy:
    """Scripted stand-in baseline: drive the point straight at the goal (uses the raw keys)."""

    def __init__(self, env):
        self.env = env
        self.resets = 0

    def reset(self, mask):
        self.resets += int(mask.sum())
        GoalSeekingPolicy.total_resets = getattr(GoalSeekingPolicy, "total_resets", 0) + int(mask.sum())

    def __call__(self, td):
        d = td["raw", "goal"] - td["raw", "rock_pos"]
        action = torch.zeros(td.shape[0], 3, device=td.device)
        action[:, :2] = (20.0 * d).clamp(-1, 1)
        td["action"] = action
        return td


class InterruptingEnv(PointMassCaptureEnv):
    """Raises KeyboardInterrupt on its 50th step (Ctrl-C mid-collection)."""

    def _step(self, tensordict):
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps == 50:
            raise KeyboardInterrupt
        return super()._step(tensordict)


# ---- fixtures --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def conf_dir(tmp_path_factory):
    return make_conf_copy(tmp_path_factory.mktemp("conf") / "conf")


@pytest.fixture(scope="module")
def trained_run(conf_dir, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "smoke"
    T.main(["--config-dir", str(conf_dir), *SMALL, "+scenario=sand", f"hydra.run.dir={run}"])
    return run


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---- tests -----------------------------------------------------------------------------------


def test_standin_env_matches_contract(conf_dir):
    env = make_standin_env(resolve_runtime(compose(SMALL, conf_dir)))
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (2, 17) and env.action_spec.shape == (2, 3)


def test_train_writes_checkpoint_metrics_config_and_plots(trained_run):
    for name in ("checkpoints/last.pt", "metrics.csv", "config.yaml", "training_curves.png"):
        assert (trained_run / name).is_file(), name
    assert any((trained_run / "tb").iterdir())
    rows = read_csv(trained_run / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert [int(r["frames"]) for r in rows] == [40, 80, 120]
    assert int(rows[-1]["episodes"]) == 12  # 2 envs x 60 steps / horizon 10
    # simulator faults per iteration, by kind (the stand-in env records none: 0, not blank)
    assert all(int(r["fault_episodes"]) == 0 and int(r["fault_episodes_grain_put_back"]) == 0 for r in rows)
    ck = load_checkpoint(trained_run / "checkpoints" / "last.pt")
    assert (ck["iteration"], ck["frames"]) == (3, 120)
    assert ck["config"]["scenario"]["name"] == "sand" and ck["choices"]["material"] == "sand"
    assert ck["config"]["ppo"]["frames_per_batch"] == 40 and ck["config"]["device"] == "cpu"
    assert set(ck["policy"]) and set(ck["value"]) and ck["optimizer"]["state"]
    assert not list((trained_run / "checkpoints").glob(".*tmp*"))  # atomic write leaves no temp file


def test_resume_continues_from_the_checkpoint(trained_run, conf_dir, tmp_path):
    run = tmp_path / "run"
    T.main(["--config-dir", str(conf_dir), *SMALL, "+scenario=sand", f"hydra.run.dir={run}"])
    before = load_checkpoint(run)
    # resume from a different cwd-relative Hydra dir: outputs go to the resumed run dir
    T.main(["--config-dir", str(conf_dir), f"resume={run}", "ppo.total_steps=200", f"hydra.run.dir={tmp_path / 'other'}"])
    after = load_checkpoint(run)
    assert (before["iteration"], before["frames"]) == (3, 120)
    assert (after["iteration"], after["frames"]) == (5, 200)
    # each process's start-up before its first iteration (not in wall_s), kept across the resume
    assert len(before["startup_s"]) == 1 and len(after["startup_s"]) == 2
    assert after["startup_s"][0] == before["startup_s"][0] and all(0.0 < t < 600.0 for t in after["startup_s"])
    assert after["config"]["ppo"]["total_steps"] == 200 and after["config"]["scenario"]["name"] == "sand"
    assert after["choices"]["material"] == "sand"  # the run's own group choices survive a resume
    assert not torch.equal(after["policy"]["module.0.module.0.0.weight"], before["policy"]["module.0.module.0.0.weight"])
    rows = read_csv(run / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 5]
    assert not (tmp_path / "other" / "metrics.csv").exists()
    with pytest.raises(SystemExit) as exc:  # changing a config group of a resumed run is refused
        T.main(["--config-dir", str(conf_dir), f"resume={run}", "+scenario=training", f"hydra.run.dir={tmp_path / 'x'}"])
    assert exc.value.code == 2


def test_evaluate_all_scenarios_writes_table_json_and_figures(trained_run, conf_dir, tmp_path, capsys):
    out = tmp_path / "eval"
    E.main(["--config-dir", str(conf_dir), f"checkpoint={trained_run / 'checkpoints' / 'last.pt'}", "scenario=all",
            "sim=ci", "device=cpu", "task.horizon=10", "episodes=4", "baseline=true", f"env_factory={FACTORY}",
            "baseline_policy=tests.test_train_pipeline:GoalSeekingPolicy", f"hydra.run.dir={out}"])
    report = json.loads((out / "eval.json").read_text())
    assert set(report["scenarios"]) == {"training", "unseen_rocks", "sand"} == set(report["baseline"])
    for name, s in report["scenarios"].items():
        assert s["episodes"] == 4 and 0.0 <= s["success_rate"] <= 1.0
        lo, hi = s["success_ci95"]
        assert lo <= s["success_rate"] <= hi
        assert math.isfinite(s["reward_mean"]) and s["reward_std"] >= 0
        assert Path(s["figure"]).is_file() and report["config"][name]["scenario"]["name"] == name
    assert report["config"]["sand"]["material"]["name"] == "sand"
    loaded = importlib.import_module("tests.test_train_pipeline").GoalSeekingPolicy  # as baseline_policy loads it
    assert loaded.total_resets == 3 * 4  # told of every episode end (4 per scenario)
    # the goal-seeking baseline succeeds nearly always on the stand-in: the table discriminates
    assert min(b["success_rate"] for b in report["baseline"].values()) >= 0.75
    table = (out / "eval_table.md").read_text()
    assert table.count("| scripted |") == 3 and table.count("| ppo |") == 3 and "±" in table
    assert "success rate [95 % CI]" in capsys.readouterr().out



def test_evaluate_can_sample_the_policy_instead_of_its_mean(trained_run, conf_dir, tmp_path):
    """policy_action=sample draws the actions at the learned std (a diagnostic); the default runs the mean. Same
    episodes (seed), so the two differ by the actions only; each says which it ran."""
    reports = {}
    for mode in ("mean", "sample", "mean"):
        out = tmp_path / f"eval_{mode}_{len(reports)}"
        E.main(["--config-dir", str(conf_dir), f"checkpoint={trained_run / 'checkpoints' / 'last.pt'}",
                "+scenario=training", "sim=ci", "device=cpu", "task.horizon=10", "episodes=4", f"env_factory={FACTORY}",
                f"policy_action={mode}", f"hydra.run.dir={out}"])
        reports[len(reports)] = (json.loads((out / "eval.json").read_text())["scenarios"]["training"],
                                 (out / "eval_table.md").read_text())
    (mean, mean_table), (sample, sample_table), (mean2, _) = reports[0], reports[1], reports[2]
    assert mean["policy_action"] == "mean" and sample["policy_action"] == "sample"
    assert "| ppo (sampled) |" in sample_table and "| ppo |" in mean_table
    assert mean["reward_mean"] == mean2["reward_mean"]  # the mean policy is deterministic
    # one record per episode, the same episodes (env, index) for both actions: they pair episode by episode
    assert len(mean["episode_records"]) == 4 and mean["episode_records"] == mean2["episode_records"]
    pairs = lambda s: sorted((r["env"], r["index"]) for r in s["episode_records"])  # noqa: E731
    assert pairs(mean) == pairs(sample) and mean["episode_records"] != sample["episode_records"]
    assert all(isinstance(r["return"], float) for r in mean["episode_records"])
    assert sample["reward_mean"] != mean["reward_mean"]  # sampled actions: other returns on the same episodes
    with pytest.raises(ConfigError, match="^policy_action: must be one of mean, sample"):
        validate(compose(["policy_action=noisy"], conf_dir))

def test_multirun_sweeps_seeds_and_scenarios(conf_dir, tmp_path):
    sweep = tmp_path / "sweep"
    T.main(["--config-dir", str(conf_dir), "-m", "seed=0,1", "+scenario=training,sand", *SMALL,
            "ppo.total_steps=40", f"hydra.sweep.dir={sweep}"])
    runs = sorted(p.parent.parent for p in sweep.glob("*/checkpoints/last.pt"))
    assert len(runs) == 4
    seen = {(load_checkpoint(r)["config"]["seed"], load_checkpoint(r)["config"]["scenario"]["name"]) for r in runs}
    assert seen == {(0, "training"), (0, "sand"), (1, "training"), (1, "sand")}


def test_keyboard_interrupt_saves_a_resumable_checkpoint(conf_dir, tmp_path):
    cfg = compose(SMALL, conf_dir)
    with pytest.raises(SystemExit) as exc:
        T.train(cfg, tmp_path / "run", make_env=InterruptingEnv)
    assert exc.value.code == 130
    ck = load_checkpoint(tmp_path / "run")
    assert (ck["iteration"], ck["frames"]) == (2, 80)  # step 50 falls in the third 20-step rollout


def test_train_refuses_scenario_all(conf_dir, tmp_path):
    with pytest.raises(ConfigError, match="scenario: all is for rockrl.evaluate"):
        T.train(compose([*SMALL, "scenario=all"], conf_dir), tmp_path / "run")


def test_missing_env_module_is_a_clear_config_error(conf_dir, tmp_path):
    cfg = compose([*SMALL, "env_factory=rockrl.no_such_env:make_env"], conf_dir)
    with pytest.raises(ConfigError, match="env_factory: module 'rockrl.no_such_env' not found"):
        T.train(cfg, tmp_path / "run")


def test_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="missing.pt: checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt: unreadable"):
        load_checkpoint(bad)
    save_checkpoint(tmp_path / "x.pt", {"policy": {}})
    with pytest.raises(CheckpointError, match="not a rockrl checkpoint"):
        load_checkpoint(tmp_path / "x.pt")


def test_rollout_keeps_unclipped_action_and_env_gets_clipped(conf_dir):
    cfg = resolve_runtime(compose([*SMALL, "ppo.log_std_init=1.0"], conf_dir))
    env = P.clip_env_actions(make_standin_env(cfg))  # the stand-in asserts |action| <= 1 in _step
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    with set_exploration_type(ExplorationType.RANDOM):  # as the collector does
        data = env.rollout(20, actor)
    assert data["action"].abs().max() > 1.0  # std e^1: the stored sample is the unclipped one
    logp = actor.get_dist(data.select("observation")).log_prob(data["action"])
    assert torch.allclose(logp, data["action_log_prob"], atol=1e-5)  # PPO's ratio uses that sample


def test_ppo_update_raises_probability_of_advantaged_actions(conf_dir):
    """One-step bandit: reward +1 when action[0] > 0, else -1; one update must move the mean up."""
    torch.manual_seed(0)
    cfg = resolve_runtime(compose([*SMALL, "ppo.total_steps=512", "ppo.steps_per_env=1", "sim.num_envs=512",
                                   "ppo.minibatch_size=128", "ppo.entropy_coef=0"], conf_dir))
    actor, critic = P.make_actor(17, 3, cfg.ppo, "cpu"), P.make_critic(17, cfg.ppo, "cpu")
    loss, adv = P.make_loss(actor, critic, cfg.ppo)
    opt = P.make_optimizer(loss, cfg.ppo)
    obs = torch.zeros(512, 1, 17)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict({"observation": obs}, [512, 1]))
    reward = torch.where(td["action"][..., :1] > 0, 1.0, -1.0)
    ones = torch.ones(512, 1, 1, dtype=torch.bool)
    td["next"] = TensorDict({"observation": obs, "reward": reward, "done": ones, "terminated": ones,
                             "truncated": ~ones}, [512, 1])
    mean_before = float(td["loc"][0, 0, 0])
    stats = P.ppo_update(td, loss, adv, opt, P.make_minibatch_buffer(512, cfg.ppo, "cpu"), cfg.ppo, 3e-3)
    with torch.no_grad():
        mean_after = float(actor(TensorDict({"observation": obs[:1]}, [1, 1]))["loc"][0, 0, 0])
    assert stats["minibatch_updates"] == 4 * 4
    assert mean_after > mean_before + 0.01, (mean_before, mean_after)
    assert 0.0 <= stats["clip_fraction"] <= 1.0 and math.isfinite(stats["loss_critic"])


def test_wilson_interval_in_eval_summary():
    rows = [{"success": 1.0, "return": 10.0, "time_to_goal": 1.0, "max_tilt": 0.01}] * 8 + \
           [{"success": 0.0, "return": 0.0, "time_to_goal": float("nan"), "max_tilt": 0.03}] * 2
    s = E.summarise(rows)
    assert s["episodes"] == 10 and s["success_rate"] == 0.8
    assert s["success_ci95"] == pytest.approx([0.490162, 0.943318], abs=2e-6)
    assert s["reward_mean"] == 8.0 and s["reward_std"] == pytest.approx(np.std([10.0] * 8 + [0.0] * 2, ddof=1))
    assert s["time_to_goal_mean"] == 1.0 and s["max_tilt_max"] == 0.03


def test_evaluate_cli_errors_are_one_line(conf_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(E, "SHIPPED_POLICY", tmp_path / "no_policy.pt")  # no checkpoint and nothing shipped
    base = ["--config-dir", str(conf_dir), "sim=ci", "device=cpu", f"env_factory={FACTORY}", f"hydra.run.dir={tmp_path}"]
    for extra, expected in ((["checkpoint=nowhere/last.pt"], "error: nowhere/last.pt: checkpoint not found"),
                            ([], "error: checkpoint: required"), (["+scenario=human", "checkpoint=x.pt"], "error: scenario.mode")):
        with pytest.raises(SystemExit) as exc:
            E.main(base + extra)
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith(expected), err


@pytest.mark.parametrize("burn_in", [True, False])
def test_resumed_staggered_run_burns_in_one_horizon_before_its_first_update(conf_dir, tmp_path, monkeypatch, burn_in):
    """A resume resets every env at once; with ppo.resume_burn_in the restored policy first collects one horizon
    (not trained on), so the first update after the resume sees episodes at spread phases again, as before it."""
    run = tmp_path / "run"
    small = [a for a in SMALL if not a.startswith(("task.horizon", "ppo.steps_per_env", "ppo.minibatch_size"))]
    args = [*small, "task.horizon=40", "ppo.steps_per_env=10", "ppo.minibatch_size=10", "ppo.stagger_episodes=true",
            f"ppo.resume_burn_in={str(burn_in).lower()}"]
    T.main(["--config-dir", str(conf_dir), *args, "ppo.total_steps=120", f"hydra.run.dir={run}"])
    phases, updates = [], []
    real_update = P.ppo_update

    def spy(data, *a, **kw):  # the env's step counters (episode phases) when the update runs
        phases.append(spy.env.t.clone())
        updates.append(int(data.numel()))
        return real_update(data, *a, **kw)

    real_make = T.make_training_env

    def make(*a, **kw):
        env, cur = real_make(*a, **kw)
        spy.env = env.base_env
        return env, cur

    monkeypatch.setattr(P, "ppo_update", spy)
    monkeypatch.setattr(T, "make_training_env", make)
    T.main(["--config-dir", str(conf_dir), f"resume={run}", "ppo.total_steps=160", f"hydra.run.dir={tmp_path / 'o'}"])
    assert load_checkpoint(run)["frames"] == 160 and len(updates) == 2  # burn-in batches are not training frames
    first = phases[0]
    if burn_in:  # 4 batches of 10 steps = one horizon of 40 before the update: phases past the first batch's 10
        assert int(first.max()) > 10
    else:  # every env reset at the resume: the first update sees only its first 10 steps
        assert int(first.max()) <= 10
    rows = read_csv(run / "metrics.csv")  # 2 envs x 10 steps = 20 frames per iteration: 6, then 2 more
    assert [int(r["iteration"]) for r in rows] == list(range(1, 9))


def test_real_env_train_resume_evaluate_smoke(tmp_path):
    """The README's two commands, shortened: the real RockCaptureEnv with sim=ci on CPU. Trained on the relative
    observation (21 entries), the checkpoint is evaluated without naming it: the policy's layout comes with it."""
    run = tmp_path / "smoke"
    short = ["sim=ci", "device=cpu", "task.horizon=6", "ppo.steps_per_env=6", "logger.progress_bar=false"]
    T.main([*short, "+scenario=sand", "ppo.total_steps=12", "task.observation=relative", f"hydra.run.dir={run}"])
    assert load_checkpoint(run)["obs_dim"] == 21
    assert load_checkpoint(run)["frames"] == 12
    T.main([*short, "+scenario=sand", f"resume={run}", "ppo.total_steps=24", f"hydra.run.dir={tmp_path / 'r2'}"])
    assert load_checkpoint(run)["frames"] == 24
    out = tmp_path / "eval"
    E.main([f"checkpoint={run / 'checkpoints' / 'last.pt'}", "+scenario=unseen_rocks", *short[:3], "episodes=2",
            f"hydra.run.dir={out}"])
    s = json.loads((out / "eval.json").read_text())["scenarios"]["unseen_rocks"]
    assert s["episodes"] == 2 and len(s["success_ci95"]) == 2 and math.isfinite(s["reward_mean"])
    assert Path(s["figure"]).is_file()
    # the reward term by term: per iteration in metrics.csv, per scenario in eval.json
    row = read_csv(run / "metrics.csv")[-1]
    assert math.isfinite(float(row["ep_term_distance_x"])) and math.isfinite(float(row["ep_return_paper"]))
    assert math.isfinite(float(row["grad_norm_actor"])) and math.isfinite(float(row["grad_norm_critic"]))
    assert s["return_paper_literal_mean"] == pytest.approx(s["reward_mean"], rel=1e-4)  # task=paper: the return
    assert all(math.isfinite(s[f"term_{k}_mean"]) for k in ("distance_x", "distance_z", "energy", "action_rate",
                                                            "tilt", "goal", "energy_literal", "energy_power"))


@pytest.mark.parametrize("use_real_env", [False, True])
def test_collected_episode_return_equals_sum_of_rewards(conf_dir, use_real_env):
    """The contract the training metrics rely on: ("next","episode","return") at a done step, as the
    Collector stores it, is that episode's summed reward (fails if the env's outputs alias state that
    its reset overwrites) and ("episode","length") its number of steps."""
    overrides = ["sim=ci", "device=cpu", "task.horizon=5"] + ([] if use_real_env else [f"env_factory={FACTORY}"])
    cfg = resolve_runtime(compose(overrides) if use_real_env else compose(overrides, conf_dir))
    env = P.clip_env_actions(load_callable(cfg.env_factory, "env_factory")(cfg))
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    collector = P.make_collector(env, actor, 20, 20, "cpu")
    data = next(iter(collector))
    collector.shutdown()
    reward = data["next", "reward"][..., 0]
    done = data["next", "done"][..., 0]
    assert done.sum() == 4  # 2 envs x 10 steps / horizon 5
    sums = reward.reshape(2, 2, 5).sum(-1).reshape(-1)
    assert torch.allclose(data["next", "episode", "return"][..., 0][done], sums, rtol=1e-4, atol=1e-4)
    assert torch.all(data["next", "episode", "length"][..., 0][done] == 5)


def test_init_from_starts_a_fresh_run_from_the_weights(trained_run, conf_dir, tmp_path, capsys):
    src = load_checkpoint(trained_run)
    runs = {}
    for name, extra in (("finetune", [f"init_from={trained_run}"]), ("fresh", [])):
        T.main(["--config-dir", str(conf_dir), *SMALL, *extra, "seed=7", "ppo.total_steps=40",
                f"hydra.run.dir={tmp_path / name}"])
        runs[name] = load_checkpoint(tmp_path / name)
    ck = runs["finetune"]
    assert (ck["iteration"], ck["frames"]) == (1, 40)  # fresh counters: one iteration of its own
    assert ck["config"]["scenario"]["name"] == "training"  # the new run's config, not the source's (sand)

    def dist(a, b):
        return sum(float((a[k] - b[k]).norm()) for k in a)
    # one PPO iteration moves the weights a little; a fresh initialisation (another seed) is far from the source's
    for part in ("policy", "value"):
        assert dist(ck[part], src[part]) < 0.1 * dist(runs["fresh"][part], src[part]), part
    with pytest.raises(SystemExit) as exc:
        T.main(["--config-dir", str(conf_dir), *SMALL, "init_from=nowhere/last.pt", f"hydra.run.dir={tmp_path / 'x'}"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert exc.value.code == 2 and len(err) == 1 and "nowhere/last.pt: checkpoint not found" in err[0], err
    with pytest.raises(SystemExit) as exc:  # one or the other: resume continues its own checkpoint
        T.main(["--config-dir", str(conf_dir), f"resume={tmp_path / 'finetune'}", f"init_from={trained_run}"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("error: init_from"), err
    T.main(["--config-dir", str(conf_dir), f"resume={tmp_path / 'finetune'}", "ppo.total_steps=80"])  # its own resume
    assert load_checkpoint(tmp_path / "finetune")["frames"] == 80


def test_validation_keeps_the_best_checkpoint_across_a_resume(conf_dir, tmp_path):
    """logger.validate_interval: the deterministic policy on the same fixed episodes every k iterations;
    val_success / val_return in metrics.csv, the best so far (success, then return) in checkpoints/best.pt and
    best.json, and a resumed run keeps comparing against the saved best."""
    run = tmp_path / "run"
    val = ["logger.validate_interval=1", "logger.validate_envs=2", "logger.validate_episodes=4"]
    T.main(["--config-dir", str(conf_dir), *SMALL, *val, "+scenario=sand", f"hydra.run.dir={run}"])
    T.main(["--config-dir", str(conf_dir), f"resume={run}", "ppo.total_steps=240", f"hydra.run.dir={tmp_path / 'o'}"])
    rows = read_csv(run / "metrics.csv")
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    scores = [(float(r["val_success"]), float(r["val_return"])) for r in rows]
    best_at = max(range(6), key=lambda i: scores[i])  # first of the best (a tie does not replace it)
    best = json.loads((run / "best.json").read_text())
    assert best["iteration"] == best_at + 1 and (best["success"], best["return"]) == pytest.approx(scores[best_at])
    ck = load_checkpoint(run / "checkpoints" / "best.pt")
    assert ck["iteration"] == best_at + 1 and ck["val_best"]["iteration"] == best_at + 1
    assert load_checkpoint(run)["val_best"]["iteration"] == best_at + 1  # last.pt carries it for the next resume
    assert len({round(s[1], 6) for s in scores}) > 1  # the policy changed between validations
    # best.pt's weights, validated again (twice), score what best.json recorded: the episodes are the same each time
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run / "config.yaml")
    actor = P.make_actor(17, 3, cfg.ppo, "cpu")
    actor.load_state_dict(ck["policy"])
    v = T.Validation(cfg, make_standin_env, actor)
    again = [v(0)[:2] for _ in range(2)]
    assert again[0] == again[1] == pytest.approx((best["success"], best["return"]))
    with pytest.raises(SystemExit) as exc:
        T.main(["--config-dir", str(conf_dir), *SMALL, "logger.validate_interval=1", "logger.validate_envs=2",
                "logger.validate_episodes=3", f"hydra.run.dir={tmp_path / 'bad'}"])
    assert exc.value.code == 2


def test_wall_clock_snapshots_are_written_once_each_mark_is_passed(conf_dir, tmp_path, monkeypatch):
    """logger.checkpoint_wall_s: checkpoints/wall_<s>s.pt once the run's wall clock passes each mark, with the
    weights of that iteration (a fake clock: 10 s per perf_counter call, so the marks fall between iterations)."""
    clock = iter(range(0, 10**6, 10))
    monkeypatch.setattr(T.time, "perf_counter", lambda: float(next(clock)))
    run = tmp_path / "run"
    T.train(compose([*SMALL, "logger.checkpoint_wall_s=[15,100000]"], conf_dir), run, make_env=make_standin_env)
    ck_dir = run / "checkpoints"
    snap = load_checkpoint(ck_dir / "wall_15s.pt")
    assert 15 <= snap["wall_s"] and snap["iteration"] < load_checkpoint(ck_dir / "last.pt")["iteration"]
    assert not (ck_dir / "wall_100000s.pt").exists()


def test_a_run_saved_before_a_machine_key_existed_resumes_with_that_key_from_todays_yaml(tmp_path):
    """A checkpoint of an older run (its machine config without machine.relief_override) loads with the keys it lacks
    from the composed config (rockrl.config.upgrade_saved, in load_checkpoint); the keys it has keep their saved
    values."""
    from rockrl.config import compose, to_container

    composed = compose(["sim=ci"])
    saved = to_container(composed)
    del saved["machine"]["relief_override"]
    saved["machine"]["relief_pressure"] = 30.0e6
    save_checkpoint(tmp_path / "old.pt", {"config": saved, "iteration": 0, "frames": 0, "policy": {}, "value": {},
                                          "optimizer": {}, "rng": {}})
    cfg = load_checkpoint(tmp_path / "old.pt")["config"]
    assert cfg["machine"]["relief_override"] == composed.machine.relief_override
    assert cfg["machine"]["relief_pressure"] == 30.0e6
