"""Train with Stable-Baselines3 PPO (the paper's own stack) on the very same env: ``python -m rockrl.train_sb3``.

Examples::

    python -m rockrl.train_sb3 sim=ci ppo.total_steps=4096 hydra.run.dir=outputs/sb3_smoke
    python -m rockrl.train_sb3 sim=ci sim.num_envs=2 ppo.total_steps=20000 task.failure_penalty=5

Composes conf/config.yaml like rockrl.train; the env is cfg.env_factory (RockCaptureEnv) seen through
rockrl.learn.gym_adapter.RockCaptureVecEnv (N envs = SB3's n_envs). The ppo group maps onto SB3's PPO (``sb3_ppo_kwargs``):

| rockrl ppo.*            | SB3 PPO                                   |
|-------------------------|-------------------------------------------|
| lr, lr_schedule         | learning_rate (constant, or lr x progress_remaining for linear) |
| frames_per_batch / N    | n_steps (= steps_per_env, capped for short runs as in rockrl.train) |
| minibatch_size / num_minibatches | batch_size (rockrl.config.minibatch_size) |
| epochs                  | n_epochs                                  |
| gamma, gae_lambda       | gamma, gae_lambda                         |
| clip_epsilon            | clip_range                                |
| entropy_coef, value_coef| ent_coef, vf_coef                         |
| max_grad_norm           | max_grad_norm                             |
| normalize_advantage     | normalize_advantage                       |
| hidden_sizes, activation| policy_kwargs net_arch=dict(pi=..., vf=...), activation_fn (128x128 tanh) |
| log_std_init, ortho_init| policy_kwargs log_std_init, ortho_init    |
| std_mode                | global only (SB3's MlpPolicy: a state-independent log-std) |
| reward_scale            | RockCaptureVecEnv(reward_scale=...)       |

The run dir receives config.yaml (resolved), ``model.zip`` (the SB3 model, written atomically: at every
logger.checkpoint_interval iterations and at the end; load with ``stable_baselines3.PPO.load``),
metrics.csv (rockrl.train's columns; SB3's losses mapped: loss_objective = policy_gradient_loss,
loss_critic = value_loss, loss_entropy = entropy_loss, entropy = -entropy_loss, action_std = std;
grad_norm is not logged by SB3: empty), tb/ (TensorBoard: SB3's keys plus rockrl/*) and
training_curves.png. task.curriculum is applied at the start of each rollout. No resume (use rockrl.train).
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import Callable

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from rockrl.config import CONF_DIR, minibatch_size, resolve_runtime, run_cli, user_errors_exit, validate
from rockrl.util.console import quiet_libraries, say
from rockrl.util.errors import ConfigError, require
from rockrl.task.reward import CurriculumSchedule
from rockrl.util.stats import EpisodeWindow
from rockrl.train import EPISODE_KEYS, MetricsCSV, seed_everything

MODEL_FILE = "model.zip"
ACTIVATION_FNS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "elu": torch.nn.ELU}
SB3_LOSS_COLUMNS = {"loss_objective": "train/policy_gradient_loss", "loss_critic": "train/value_loss",
                    "loss_entropy": "train/entropy_loss", "kl_approx": "train/approx_kl",
                    "clip_fraction": "train/clip_fraction", "explained_variance": "train/explained_variance",
                    "action_std": "train/std", "lr": "train/learning_rate"}


def sb3_ppo_kwargs(ppo: DictConfig, num_envs: int) -> dict:
    """SB3 ``PPO(...)`` keyword arguments from a resolved rockrl ppo group (the table in the module docstring)."""
    require(ppo.frames_per_batch is not None, "ppo.frames_per_batch", "unresolved; call resolve_runtime first")
    lr = float(ppo.lr)
    learning_rate = (lambda progress_remaining: lr * progress_remaining) if ppo.lr_schedule == "linear" else lr
    hidden = [int(h) for h in ppo.hidden_sizes]
    return dict(
        learning_rate=learning_rate, n_steps=int(ppo.frames_per_batch) // int(num_envs),
        batch_size=minibatch_size(ppo), n_epochs=int(ppo.epochs), gamma=float(ppo.gamma),
        gae_lambda=float(ppo.gae_lambda), clip_range=float(ppo.clip_epsilon), ent_coef=float(ppo.entropy_coef),
        vf_coef=float(ppo.value_coef), max_grad_norm=float(ppo.max_grad_norm),
        normalize_advantage=bool(ppo.normalize_advantage),
        policy_kwargs=dict(net_arch=dict(pi=hidden, vf=list(hidden)), activation_fn=ACTIVATION_FNS[str(ppo.activation)],
                           log_std_init=float(ppo.log_std_init), ortho_init=bool(ppo.ortho_init)))


def save_model_atomic(model, path: str | os.PathLike) -> Path:
    """``model.save`` into a temp file of the same dir, fsync, then os.replace: a kill leaves the old zip intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        model.save(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def _make_callback(run_dir: Path, cfg: DictConfig, vec_env, curriculum, total_iterations: int):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    log = cfg.logger

    class RockRLCallback(BaseCallback):
        """Episode window, curriculum, metrics.csv rows, atomic model checkpoints and the progress bar."""

        def _on_training_start(self) -> None:
            self.window = EpisodeWindow(int(log.episode_window))
            self.metrics = MetricsCSV(run_dir / "metrics.csv", None) if log.csv else None
            self.iteration, self.pending = 0, None
            self.start = self.t_iter = time.perf_counter()
            self.frames_at_iter = self.num_timesteps
            self.bar = tqdm(total=total_iterations * int(cfg.ppo.frames_per_batch), unit="step", dynamic_ncols=True,
                            disable=not log.progress_bar, file=sys.stderr)

        def _on_rollout_start(self) -> None:
            self._flush()  # the previous iteration's PPO update has run: its losses are in the logger now
            if curriculum is not None:
                vec_env.env.set_goal_tolerance(curriculum(self.num_timesteps))

        def _on_step(self) -> bool:
            eps = [info["episode_info"] for info in self.locals["infos"] if "episode_info" in info]
            if eps:
                self.window.add(**{k: [e.get(k, math.nan) for e in eps] for k in EPISODE_KEYS})
            return True

        def _on_rollout_end(self) -> None:
            self.iteration += 1
            now = time.perf_counter()
            w, frames = self.window, self.num_timesteps
            sps = (frames - self.frames_at_iter) / max(now - self.t_iter, 1e-9)
            self.t_iter, self.frames_at_iter = now, frames
            self.pending = {"iteration": self.iteration, "frames": frames, "wall_s": now - self.start,
                            "env_steps_per_s": sps, "episodes": w.total, "success_rate": w.mean("success"),
                            "ever_success_rate": w.mean("ever_success"), "return_mean": w.mean("return"),
                            "length_mean": w.mean("length"), "time_to_goal": w.mean("time_to_goal"),
                            "max_tilt": w.mean("max_tilt"), "rock_thrown_rate": w.mean("rock_thrown"),
                            "energy": w.mean("energy")}
            for k in ("success_rate", "return_mean", "ever_success_rate", "energy"):
                self.logger.record(f"rockrl/{k}", self.pending[k])
            if curriculum is not None:
                self.logger.record("rockrl/goal_tolerance", vec_env.env.goal_tolerance)
            self.bar.update(frames - self.bar.n)
            self.bar.set_postfix(sps=f"{sps:.0f}", success=f"{w.mean('success'):.2f}", ret=f"{w.mean('return'):.1f}")
            if self.iteration % int(log.checkpoint_interval) == 0:
                save_model_atomic(self.model, run_dir / MODEL_FILE)

        def _on_training_end(self) -> None:
            self._flush()
            self.bar.close()

        def _flush(self) -> None:
            if self.pending is None:
                return
            values = self.logger.name_to_value
            row = dict(self.pending)
            for col, key in SB3_LOSS_COLUMNS.items():
                if key in values:
                    row[col] = float(values[key])
            if "train/entropy_loss" in values:
                row["entropy"] = -float(values["train/entropy_loss"])
            if self.metrics and (self.iteration % int(log.log_interval) == 0 or self.iteration == total_iterations):
                self.metrics.write(row)
            self.pending = None

    return RockRLCallback()


def train_sb3(cfg: DictConfig, run_dir: str | Path, make_env: Callable | None = None) -> dict:
    """Train SB3 PPO with ``cfg``; returns a summary dict (run_dir, frames, iterations, model, success_rate, ...).

    ``make_env(cfg) -> RockCaptureEnv`` defaults to cfg.env_factory (rockrl.task.env:make_env).
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

    from rockrl.config import load_callable
    from rockrl.learn.gym_adapter import RockCaptureVecEnv

    validate(cfg)
    if cfg.scenario.name == "all":
        raise ConfigError("scenario: all is for rockrl.evaluate; train one scenario per run (or sweep with -m)")
    require(cfg.resume is None, "resume", "not supported by rockrl.train_sb3 (use rockrl.train)", cfg.resume)
    require(cfg.ppo.std_mode == "global", "ppo.std_mode", "must be global for rockrl.train_sb3 (SB3's MlpPolicy learns "
            "one state-independent log-std; use rockrl.train)", cfg.ppo.std_mode)
    cfg = resolve_runtime(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    seed_everything(int(cfg.seed))
    env = (make_env or load_callable(cfg.env_factory, "env_factory"))(cfg)
    vec_env = RockCaptureVecEnv(env, reward_scale=float(cfg.ppo.reward_scale))
    curriculum = CurriculumSchedule.from_cfg(cfg.task)
    n, fpb = vec_env.num_envs, int(cfg.ppo.frames_per_batch)
    total_iterations = math.ceil(int(cfg.ppo.total_steps) / fpb)
    model = PPO("MlpPolicy", vec_env, seed=int(cfg.seed), device=str(cfg.device), verbose=0,
                stats_window_size=int(cfg.logger.episode_window), **sb3_ppo_kwargs(cfg.ppo, n))
    tb = str(run_dir / "tb")
    model.set_logger(Logger(tb, [TensorBoardOutputFormat(tb)] if cfg.logger.tensorboard else []))
    say(f"rockrl.train_sb3: run dir {run_dir} | device {cfg.device} | {n} envs | {fpb} frames/iteration | "
        f"{total_iterations} iterations | scenario {cfg.scenario.name}")
    callback = _make_callback(run_dir, cfg, vec_env, curriculum, total_iterations)
    interrupted = False
    try:
        model.learn(total_timesteps=int(cfg.ppo.total_steps), callback=callback, log_interval=int(cfg.logger.log_interval))
    except KeyboardInterrupt:
        interrupted = True
    path = save_model_atomic(model, run_dir / MODEL_FILE)
    vec_env.close()
    if interrupted:
        say(f"interrupted: model {path}")
        raise SystemExit(130)
    if cfg.logger.plots and cfg.logger.csv and (run_dir / "metrics.csv").is_file():
        from rockrl.viz.plots import plot_training_curves

        plot_training_curves(run_dir / "metrics.csv", run_dir / "training_curves.png")
    w = callback.window
    summary = {"run_dir": str(run_dir), "frames": int(model.num_timesteps), "iterations": callback.iteration,
               "model": str(path), "success_rate": w.mean("success"), "return_mean": w.mean("return"),
               "episodes": w.total}
    say(f"done: {summary['frames']} frames, {summary['iterations']} iterations, success "
        f"{summary['success_rate']:.3f} (last {w.size} episodes), model {path}")
    return summary


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    quiet_libraries()
    with user_errors_exit():
        train_sb3(cfg, Path(HydraConfig.get().runtime.output_dir))


def main(argv: list[str] | None = None) -> None:
    run_cli(_hydra_main, argv)


if __name__ == "__main__":
    main()
