"""Evaluate a trained policy per scenario: ``python -m rockrl.evaluate checkpoint=... +scenario=...``.

Examples::

    python -m rockrl.evaluate              # the shipped policy (assets/policies), every scenario
    python -m rockrl.evaluate checkpoint=outputs/smoke/checkpoints/last.pt +scenario=unseen_rocks sim=ci episodes=4
    python -m rockrl.evaluate checkpoint=outputs/run/checkpoints/last.pt scenario=all baseline=true

The deterministic policy (the Gaussian's mean, clipped to [-1, 1]: the controller a machine would run) runs
``episodes`` episodes per scenario (``policy_action=sample`` draws its actions from the Gaussian at its learned std
instead, as in training: a diagnostic of the gap between the two, reported as controller "ppo (sampled)" and
``policy_action`` in eval.json); every env contributes the same number of episodes, ceil(episodes / num_envs), so early-ending
(truncated) episodes are not over-represented. Written to the run dir (Hydra's, or hydra.run.dir=...):

- ``eval.json``: per scenario (and per baseline scenario when baseline=true) episodes, success_rate,
  success_ci95 [low, high] (Wilson), reward_mean, reward_std (sample std, ddof=1), ever_success_rate,
  time_to_goal_mean/std (s, over episodes that reached C_goal), max_tilt_mean/max (rad),
  rock_thrown_rate, energy_mean (kJ), length_mean, figure, and the safety metrics (rockrl.task.safety):
  max_bucket_speed_near_cabin_mean/max (m/s, within task.cabin_radius of the swing pin),
  max_force_ratio_mean/max (largest cylinder force / relief capacity), energy_std, and the reward term by term
  where the env reports it (rockrl.task.env): term_<name>_mean/std of each term's per-episode sum (distance_x,
  distance_z, energy, action_rate, tilt, goal, failure, shaping, energy_literal, energy_power) and
  return_paper_mean/std (the paper's five terms + goal, energy read as power, no shaping), return_paper_literal_*;
  simulator faults: fault_episodes {kind: episodes with a fault of that kind (rockrl.sim.world.FAULT_KINDS), any: of any
  kind}, sim_fault_episodes (ended by a fatal fault), grains_put_back; the rock's offset from the goal at the last step
  (rock_goal_dx/dz_mean/std, m, and rock_goal_offset_median: the median of max(|dx|, |dz|), which C_proximity
  judges against delta_prox); and ``episode_records``, one row per episode (EPISODE_RECORD_KEYS, with its env and
  its index in that env): every controller of a scenario plays the same episodes, so two controllers, or two
  evaluations with the same seed, compare episode by episode.
- ``eval_table.md``: the paper-style table (also printed).
- ``episode_<scenario>.png``: the paper's three figures for one randomly sampled successful episode
  among the recorded envs (the first ``RECORD_ENVS``); if none succeeded, the highest-return one, titled so.
- ``video=true``: ``videos/<scenario>.mp4`` and ``.gif`` of one policy episode (env 0, same seed), its
  recording in ``episodes/<scenario>.npz`` (re-render with ``python -m rockrl.replay``).

Human operator: ``+scenario=human`` needs no checkpoint; it summarises the episodes recorded by
``python -m rockrl.teleop`` under ``<run dir>/episodes/human`` (same hydra.run.dir). Any evaluation
into a run dir holding such episodes adds the "human" row to the table and eval.json ("human").

Success is ("episode","success") from the env: C_goal holds at the episode's last step, with the
configured task.delta_prox (the paper's 0.2 m): a training curriculum (task.curriculum) never applies here.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Callable

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rockrl.learn import ppo as P
from rockrl.util.checkpoint import load_checkpoint
from rockrl.learn.demos import controller_for
from rockrl.config import CONF_DIR, compose, from_container, load_callable, resolve_runtime, run_cli, user_errors_exit, validate
from rockrl.util.console import quiet_libraries, say
from rockrl.util.errors import CheckpointError, require
from rockrl.util.jsonio import write_json
from rockrl.viz.plots import plot_episode
from rockrl.util.stats import mean_std, wilson_interval
from rockrl.util.tracking import Trackers

RECORD_ENVS = 4  # envs whose per-step trajectories are recorded for the figures
# the trained policy shipped with the repo (weights + the config it was trained with): evaluated when no
# checkpoint is given; written by scripts/ship_policy.py from a training run
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "assets" / "policies" / "rockrl_ppo.pt"


def load_policy(checkpoint: str | Path, obs_dim: int, action_dim: int, device, ckpt: dict | None = None) -> P.ProbabilisticActor:
    """The checkpoint's actor, built from the checkpoint's own ppo config (network shape, frame stack, LSTM).

    ``obs_dim`` is the width of the policy's input (``P.policy_in_key``) in the env made by ``policy_env``."""
    ckpt = ckpt if ckpt is not None else load_checkpoint(checkpoint, map_location="cpu")
    ppo = from_container(ckpt["config"]["ppo"])
    saved = (ckpt.get("obs_dim"), ckpt.get("action_dim"))
    if saved != (None, None) and saved != (obs_dim, action_dim):
        raise CheckpointError(f"{checkpoint}: trained for obs/action dims {saved}, env has {(obs_dim, action_dim)}")
    actor = P.make_actor(obs_dim, action_dim, ppo, device)
    try:
        actor.load_state_dict(ckpt["policy"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{checkpoint}: policy weights do not fit ({(str(exc).splitlines() or [''])[0]})") from None
    return actor.eval()


def with_policy_observation(cfg: DictConfig, ckpt: dict) -> DictConfig:
    """``cfg`` with the observation layout the checkpoint's policy was trained on (its task.observation: paper or
    relative, rockrl.task.env): the layout is the policy's input, not a property of the scenario evaluated, so a
    policy trained with task.observation=relative is evaluated, replayed and benchmarked with it by default."""
    saved = ckpt.get("config", {}).get("task", {}).get("observation")
    if saved is not None and saved != cfg.task.observation:
        cfg = cfg.copy()
        with open_dict(cfg):
            cfg.task.observation = saved
    return cfg


def policy_env(base_env, ckpt: dict):
    """``base_env`` as the checkpoint's policy saw it in training: clipped actions, its frame stack
    (ppo.frame_stack) and, for an LSTM policy, ``is_init`` (the recurrent-state primers follow in
    ``P.add_recurrent_primers``)."""
    return P.make_policy_env(base_env, from_container(ckpt["config"]["ppo"]))


def policy_and_env(base_env, checkpoint: str | Path, ckpt: dict, device):
    """(env, actor) for a rollout of the checkpoint's policy: ``base_env`` wrapped by ``policy_env``, the actor from
    ``load_policy`` sized to that env's policy input, and the recurrent-state primers of an LSTM policy added."""
    env = policy_env(base_env, ckpt)
    obs_dim = int(env.observation_spec[P.policy_in_key(from_container(ckpt["config"]["ppo"]))].shape[-1])
    actor = load_policy(checkpoint, obs_dim, int(env.action_spec.shape[-1]), device, ckpt)
    P.add_recurrent_primers(env, actor)
    return env, actor


def _xz(v: torch.Tensor) -> np.ndarray:
    """(x, z) from a raw position: (..., 2) as is, (..., 3) as (x, z) of (x, y, z)."""
    v = v.detach().cpu().float()
    return (v[..., [0, 2]] if v.shape[-1] == 3 else v[..., :2]).numpy()


def run_episodes(env, policy: Callable, episodes: int, task: DictConfig, dt: float,
                 record_envs: int = RECORD_ENVS, exploration: ExplorationType = ExplorationType.DETERMINISTIC,
                 ) -> tuple[list[dict], list[dict]]:
    """Roll ``policy`` until every env finished ceil(episodes/N) episodes: deterministically (the Gaussian's mean),
    or sampling from it with ``exploration=ExplorationType.RANDOM`` (``policy_action=sample``).

    A policy with a ``reset(mask)`` method (a stateful controller such as the scripted baseline) is
    told which envs started a new episode after each step. Returns (per-episode info rows, recorded
    trajectories of the first ``record_envs`` envs).
    """
    n = int(env.batch_size[0])
    per_env = math.ceil(episodes / n)
    horizon = int(task.horizon)
    scale = torch.tensor(list(task.action_scale), dtype=torch.float32)
    counts = np.zeros(n, dtype=int)
    rows: list[dict] = []
    trajectories: list[dict] = []
    rec = list(range(min(record_envs, n)))
    buf = {i: [] for i in rec}
    td = env.reset()
    max_steps = (per_env + 1) * horizon + 10
    with torch.no_grad(), set_exploration_type(exploration):
        for _ in range(max_steps):
            if (counts >= per_env).all():
                break
            td = policy(td)
            # step, read this step's values, then reset the finished envs: reading before the reset
            # keeps the numbers right even if an env's outputs alias state that its reset overwrites
            td = env.step(td)
            nxt = td.get("next")
            raw = nxt.get("raw", None)
            action = td.get("action").clamp(-1, 1).cpu()
            for i in rec:
                if counts[i] < per_env and raw is not None:
                    buf[i].append({"rock": _xz(raw["rock_pos"][i]), "bucket": _xz(raw["bucket_pos"][i]),
                                   "goal": _xz(raw["goal"][i]), "cmd": (action[i] * scale).numpy(),
                                   "pitch": float(raw["pitch"][i].reshape(-1)[0]),
                                   "roll": float(raw["roll"][i].reshape(-1)[0])})
            done = nxt.get("done").reshape(n)
            for i in torch.nonzero(done).reshape(-1).tolist():
                if counts[i] >= per_env:
                    continue
                ep = nxt.get("episode")[i]
                row = {k: float(ep.get(k).float().reshape(-1)[0]) for k in ep.keys()}
                row["env"], row["index"] = i, int(counts[i])
                rows.append(row)
                if i in buf and buf[i]:
                    steps = buf[i]
                    trajectories.append({
                        "t": dt * np.arange(1, len(steps) + 1), "rock_xz": np.stack([s["rock"] for s in steps]),
                        "bucket_xz": np.stack([s["bucket"] for s in steps]), "goal_xz": steps[-1]["goal"],
                        "speed_command": np.stack([s["cmd"] for s in steps]),
                        "pitch": np.array([s["pitch"] for s in steps]), "roll": np.array([s["roll"] for s in steps]),
                        "delta_prox": float(task.delta_prox), "delta_tilt": float(task.delta_tilt),
                        "success": bool(row.get("success", 0.0) > 0.5), "return": row.get("return", math.nan)})
                    buf[i] = []
                counts[i] += 1
            td = env.maybe_reset(env.step_mdp(td))
            if bool(done.any()) and callable(getattr(policy, "reset", None)):
                policy.reset(done.cpu().numpy())  # stateful controllers (scripted baseline) restart per env
        else:
            raise RuntimeError(f"evaluation: envs did not finish {per_env} episodes within {max_steps} steps "
                               f"(task.horizon={horizon}); the env must end episodes at the horizon")
    return rows, trajectories


# per-episode columns kept in eval.json's episode_records (the env's episode info, rockrl.task.env)
EPISODE_RECORD_KEYS = ("env", "index", "success", "ever_success", "return", "time_to_goal", "rock_thrown",
                       "max_rock_speed", "rock_goal_dx", "rock_goal_dz", "fault_flags")


def episode_records(rows: list[dict]) -> list[dict]:
    """The rows' EPISODE_RECORD_KEYS (those present), in the order the episodes ended; integers where they count."""
    ints = {"env", "index", "fault_flags"}
    return [{k: (int(r[k]) if k in ints else r[k]) for k in EPISODE_RECORD_KEYS if k in r} for r in rows]


def summarise(rows: list[dict]) -> dict:
    """The paper's table entries plus diagnostics, from per-episode rows."""
    col = lambda k: np.array([r.get(k, math.nan) for r in rows], dtype=float)  # noqa: E731
    n = len(rows)
    k = int(np.nansum(col("success") > 0.5))
    low, high = wilson_interval(k, n)
    rmean, rstd = mean_std(col("return"))
    ttg = col("time_to_goal")
    tmean, tstd = mean_std(ttg[np.isfinite(ttg) & (ttg > 0)])
    tilt = col("max_tilt")
    nanmean = lambda x: float(np.nanmean(x)) if np.isfinite(x).any() else math.nan  # noqa: E731
    nanmax = lambda x: float(np.nanmax(x)) if np.isfinite(x).any() else math.nan  # noqa: E731
    cabin, force = col("max_bucket_speed_near_cabin"), col("max_force_ratio")
    # the reward term by term (the env's per-episode sums term_<name>, return_paper[_literal]): mean and std each
    terms = {}
    for key in sorted({k for r in rows for k in r if k.startswith("term_") or k.startswith("return_paper")}):
        terms[f"{key}_mean"], terms[f"{key}_std"] = mean_std(col(key))
    offsets = {}
    if any("rock_goal_dx" in r for r in rows):
        dx, dz = col("rock_goal_dx"), col("rock_goal_dz")
        for key, x in (("rock_goal_dx", dx), ("rock_goal_dz", dz)):
            offsets[f"{key}_mean"], offsets[f"{key}_std"] = mean_std(x)
        offsets["rock_goal_offset_median"] = float(np.nanmedian(np.maximum(np.abs(dx), np.abs(dz))))
    return {**terms, **offsets, "episodes": n, "successes": k, "success_rate": k / n if n else math.nan, "success_ci95": [low, high],
            "reward_mean": rmean, "reward_std": rstd, "ever_success_rate": nanmean(col("ever_success") > 0.5),
            "time_to_goal_mean": tmean, "time_to_goal_std": tstd, "max_tilt_mean": nanmean(tilt),
            "max_tilt_max": nanmax(tilt),
            "rock_thrown_rate": nanmean(np.where(np.isfinite(col("rock_thrown")), col("rock_thrown") > 0.5, np.nan)),
            "energy_mean": nanmean(col("energy")), "energy_std": mean_std(col("energy"))[1],
            "max_bucket_speed_near_cabin_mean": nanmean(cabin), "max_bucket_speed_near_cabin_max": nanmax(cabin),
            "max_force_ratio_mean": nanmean(force), "max_force_ratio_max": nanmax(force),
            "length_mean": nanmean(col("length")), **fault_summary(rows)}


def fault_summary(rows: list[dict]) -> dict:
    """Simulator faults of the episodes (their ``fault_flags``, rockrl.sim.world.FAULT_KINDS): ``fault_episodes``
    {kind: episodes with a fault of that kind, "any": with one of any kind}, ``sim_fault_episodes`` (ended by a
    fatal one) and ``grains_put_back`` (summed); {} for rows without the record (teleop episodes)."""
    from rockrl.sim.world import fault_kind_counts

    flags = [r["fault_flags"] for r in rows if math.isfinite(r.get("fault_flags", math.nan))]
    if not flags:
        return {}
    return {"fault_episodes": fault_kind_counts(np.asarray(flags)),
            "sim_fault_episodes": int(sum(r.get("sim_fault", 0.0) > 0.5 for r in rows)),
            "grains_put_back": int(sum(r.get("grains_put_back", 0.0) for r in rows))}


def format_table(results: dict[str, dict[str, dict]]) -> str:
    """Markdown table, one row per (scenario, controller)."""
    f = lambda x, d=2: "n/a" if x is None or not math.isfinite(x) else f"{x:.{d}f}"  # noqa: E731
    lines = ["| scenario | controller | episodes | success rate [95 % CI] | cumulative reward | "
             "time to goal [s] | max tilt [rad] | rock thrown | energy [kJ] | bucket speed near cabin [m/s] | "
             "force / relief |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for scenario, by_ctrl in results.items():
        for ctrl, s in by_ctrl.items():
            lo, hi = s["success_ci95"]
            label = f"{ctrl} (sampled)" if s.get("policy_action") == "sample" else ctrl
            lines.append(f"| {scenario} | {label} | {s['episodes']} | {f(s['success_rate'])} [{f(lo)}, {f(hi)}] | "
                         f"{f(s['reward_mean'])} ± {f(s['reward_std'])} | {f(s['time_to_goal_mean'])} ± "
                         f"{f(s['time_to_goal_std'])} | {f(s['max_tilt_mean'], 3)} (max {f(s['max_tilt_max'], 3)}) | "
                         f"{f(s.get('rock_thrown_rate'))} | {f(s.get('energy_mean'), 0)} ± {f(s.get('energy_std'), 0)} | "
                         f"{f(s.get('max_bucket_speed_near_cabin_mean'))} (max {f(s.get('max_bucket_speed_near_cabin_max'))}) | "
                         f"{f(s.get('max_force_ratio_mean'))} (max {f(s.get('max_force_ratio_max'))}) |")
    return "\n".join(lines)


def pick_episode(trajectories: list[dict], rng: np.random.Generator) -> dict | None:
    """A random successful recorded episode (as the paper); else the highest-return one."""
    if not trajectories:
        return None
    wins = [t for t in trajectories if t["success"]]
    if wins:
        chosen = dict(wins[int(rng.integers(len(wins)))])
        chosen["title"] = "sampled successful episode"
    else:
        chosen = dict(max(trajectories, key=lambda t: -math.inf if not math.isfinite(t["return"]) else t["return"]))
        chosen["title"] = "no recorded episode succeeded: highest-return episode shown"
    return chosen


def human_summary(run_dir: str | Path) -> dict | None:
    """Summary of the episodes ``python -m rockrl.teleop`` recorded under <run_dir>/episodes/human; None if none."""
    from rockrl.replay import HUMAN_EPISODE_DIR, load_rows

    rows = load_rows(Path(run_dir) / HUMAN_EPISODE_DIR)
    return summarise(rows) if rows else None


def evaluate(scenarios: list[tuple[str, DictConfig]], run_dir: str | Path, make_env: Callable | None = None,
             make_baseline: Callable | None = None) -> dict:
    """Evaluate cfg.checkpoint on each (name, cfg) scenario; writes eval.json, eval_table.md, figures.

    ``make_env(cfg)`` defaults to cfg.env_factory (rockrl.task.env:make_env); ``make_baseline(env)`` (used
    when cfg.baseline) to cfg.baseline_policy (rockrl.task.scripted:EarlyCurlCapturePolicy), called with the env. Returns the eval.json content.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict]] = {}
    report = {"checkpoint": None, "scenarios": {}, "baseline": {}}
    for name, cfg in scenarios:
        validate(cfg)
        if cfg.scenario.mode == "human":  # no policy: the episodes recorded by python -m rockrl.teleop
            human = human_summary(run_dir)
            require(human is not None, "scenario.mode", f"human: no recorded teleop episodes under "
                    f"{run_dir / 'episodes' / 'human'} (record them: python -m rockrl.teleop hydra.run.dir={run_dir})")
            results[name] = {"human": human}
            report.setdefault("human", {})[name] = human
            report.setdefault("config", {})[name] = OmegaConf.to_container(cfg, resolve=True)
            continue
        cfg = resolve_eval_runtime(cfg)
        ckpt = load_checkpoint(cfg.checkpoint, map_location="cpu")  # fail fast, before building the env
        cfg = with_policy_observation(cfg, ckpt)
        device = torch.device(cfg.device)
        torch.manual_seed(int(cfg.seed))
        env, actor = policy_and_env((make_env or load_callable(cfg.env_factory, "env_factory"))(cfg), cfg.checkpoint,
                                    ckpt, device)
        env.set_seed(int(cfg.seed))
        report["checkpoint"] = str(cfg.checkpoint)
        dt = 1.0 / float(cfg.sim.control_hz)
        controllers = [("ppo", actor)]
        if cfg.baseline:
            controllers.append(("scripted", controller_for(env.base_env, cfg, make_baseline)))
        results[name] = {}
        say_episode_count(name, int(cfg.episodes), int(env.batch_size[0]))
        for ctrl, policy in controllers:
            env.set_seed(int(cfg.seed))  # same episode randomisation for every controller
            sample = ctrl == "ppo" and cfg.policy_action == "sample"
            rows, trajs = run_episodes(env, policy, int(cfg.episodes), cfg.task, dt, exploration=(
                ExplorationType.RANDOM if sample else ExplorationType.DETERMINISTIC))
            summary = summarise(rows)
            summary["episode_records"] = episode_records(rows)
            if ctrl == "ppo":
                summary["policy_action"] = str(cfg.policy_action)
            chosen = pick_episode(trajs, np.random.default_rng(int(cfg.seed)))
            if chosen is not None:
                suffix = "" if ctrl == "ppo" else f"_{ctrl}"
                chosen["title"] = f"{name} / {ctrl}: {chosen['title']}"
                summary["figure"] = str(plot_episode(chosen, run_dir / f"episode_{name}{suffix}.png"))
            if cfg.video and ctrl == "ppo":  # one episode of env 0 from the same seed, rendered (rockrl.replay)
                from rockrl.replay import record_scenario_video

                summary["video"] = record_scenario_video(env, policy, run_dir, name, int(cfg.seed))
            results[name][ctrl] = summary
            (report["scenarios"] if ctrl == "ppo" else report["baseline"])[name] = summary
        env.close()
        report.setdefault("config", {})[name] = OmegaConf.to_container(cfg, resolve=True)
    if not any("human" in by_ctrl for by_ctrl in results.values()) and (human := human_summary(run_dir)) is not None:
        results["human"] = {"human": human}
        report.setdefault("human", {})["human"] = human
    table = format_table(results)
    (run_dir / "eval_table.md").write_text(table + "\n")
    write_json(run_dir / "eval.json", report)  # strict JSON: null where a figure has no value (NaN)
    if scenarios:
        send_to_trackers(scenarios[0][1].logger, run_dir, report, results)
    say(table, file=sys.stdout)
    say(f"wrote {', '.join(written_artefacts(report, run_dir))}")
    return report


def send_to_trackers(log_cfg, run_dir: Path, report: dict, results: dict) -> None:
    """logger.trackers (W&B, MLflow; rockrl.util.tracking): each scenario's figures as ``eval/<scenario>/<controller>/
    <figure>``, the report's config, and each scenario's video (video=true) as ``video/<scenario>``."""
    trackers = Trackers(log_cfg, run_dir, run_dir.name)
    if not trackers:
        return
    trackers.log_config({"checkpoint": report.get("checkpoint"), **report.get("config", {})})
    for name, by_ctrl in results.items():
        for ctrl, summary in by_ctrl.items():
            trackers.log_row(summary, step=0, prefix=f"eval/{name}/{ctrl}")
            video = summary.get("video") or {}
            if video.get("gif"):
                import imageio.v3 as iio

                frames = iio.imread(video["gif"], index=None)[..., :3]
                try:
                    trackers.log_video(f"video/{name}", frames, fps=30)
                except ImportError as exc:  # W&B encodes videos with moviepy (the rockrl[tracking] extra has it)
                    say(f"rockrl.evaluate: video/{name} not sent to the trackers: {str(exc).splitlines()[0]}")
    trackers.close()


def say_episode_count(name: str, episodes: int, num_envs: int) -> None:
    """Every env plays the same number of episodes: ``episodes`` rounds up to whole batches of num_envs; say so."""
    runs = math.ceil(episodes / num_envs) * num_envs
    if runs != episodes:
        say(f"rockrl.evaluate: {name}: episodes={episodes} runs {runs} episodes ({runs // num_envs} per env x "
            f"sim.num_envs={num_envs}: every env plays as many)")


def written_artefacts(report: dict, run_dir: Path) -> list[str]:
    """eval.json, eval_table.md and every figure, video and recorded episode the report names."""
    paths = [str(run_dir / "eval.json"), str(run_dir / "eval_table.md")]
    for part in ("scenarios", "baseline"):
        for summary in report.get(part, {}).values():
            paths += [summary["figure"]] if "figure" in summary else []
            video = summary.get("video") or {}
            paths += [video[k] for k in ("mp4", "gif", "episode") if k in video]
    return paths


def resolve_eval_runtime(cfg: DictConfig) -> DictConfig:
    """resolve_runtime for evaluation: the checkpoint (null = the shipped policy, SHIPPED_POLICY) and, when
    sim.num_envs is auto, no more envs than episodes (each env runs ceil(episodes / num_envs) episodes)."""
    with open_dict(cfg):
        if cfg.checkpoint is None:
            require(SHIPPED_POLICY.is_file(), "checkpoint", f"required: no checkpoint given and no shipped policy "
                    f"at {SHIPPED_POLICY} (pass checkpoint=<run dir>/checkpoints/last.pt)")
            cfg.checkpoint = str(SHIPPED_POLICY)
        auto_envs = cfg.sim.num_envs is None
    cfg = resolve_runtime(cfg)
    if auto_envs:
        with open_dict(cfg):
            cfg.sim.num_envs = min(int(cfg.sim.num_envs), int(cfg.episodes))
    return cfg


def scenario_configs(cfg: DictConfig, overrides: list[str]) -> list[tuple[str, DictConfig]]:
    """``scenario=all`` expands into one composed config per member; otherwise the config itself."""
    if cfg.scenario.name != "all":
        return [(str(cfg.scenario.name), cfg)]
    rest = [o for o in overrides if not o.lstrip("+~").startswith("scenario=")]
    return [(m, compose(rest + [f"+scenario={m}"])) for m in cfg.scenario.members]


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    quiet_libraries()
    with user_errors_exit():
        evaluate(scenario_configs(cfg, list(hc.overrides.task)), Path(hc.runtime.output_dir))


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    keys = {a.lstrip("+~").partition("=")[0] for a in args if "=" in a}
    if not keys & {"checkpoint", "scenario"}:  # out of the box: the shipped policy over every scenario
        args.append("scenario=all")
    run_cli(_hydra_main, args)


if __name__ == "__main__":
    main()
