"""Train the rock-capturing PPO controller: ``python -m rockrl.train [overrides]``.

Examples::

    python -m rockrl.train +scenario=sand sim=ci ppo.total_steps=4096 hydra.run.dir=outputs/smoke
    python -m rockrl.train ppo=gpu                       # thousands of envs on one GPU
    python -m rockrl.train resume=outputs/smoke ppo.total_steps=8192   # continue / extend a run
    python -m rockrl.train init_from=assets/policies/rockrl_ppo.pt ppo=gpu ppo.lr=1e-4   # fine-tune: a new run
    python -m rockrl.train -m seed=0,1,2 +scenario=training,sand sim=ci ppo.total_steps=4096

The run dir (Hydra's outputs/<date>/<time>, or hydra.run.dir=...) receives config.yaml (resolved),
metrics.csv, tb/ (TensorBoard), checkpoints/last.pt and training_curves.png (with logger.validate_interval also
checkpoints/best.pt and best.json: the best validation so far, :class:`Validation`). ``resume=<run dir>``
writes into that run dir: the saved config is reused, single-key overrides on the command line are
applied on top (e.g. a larger ppo.total_steps), group overrides must match the saved choices; the device
and the distributed block are run-time choices (taken from the command line, not the saved run).

``wall_s`` (metrics.csv, checkpoints) is the training's wall clock from the first iteration on, summed over resumes;
the start-up before it (imports, env and bed bank, Warp kernels, networks, collector) is printed at the start and
kept per process in each checkpoint's ``startup_s`` list.

Multi-GPU (rockrl.learn.distributed): ``torchrun --nproc_per_node=K -m rockrl.train ...`` or
``python -m rockrl.train distributed=true [distributed.nproc=K]``; one World per GPU, gradients averaged.
"""

from __future__ import annotations

import csv
import math
import random
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

import rockrl
from rockrl.learn import demos
from rockrl.learn import distributed as D
from rockrl.learn import ppo as P
from rockrl.util.cfg import with_num_envs
from rockrl.util.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from rockrl.config import (CONF_DIR, _group_names, from_container, load_callable, resolve_runtime, run_cli, to_container,
                           user_errors_exit, validate)
from rockrl.util.console import quiet_libraries, say
from rockrl.util.errors import CheckpointError, ConfigError, require
from rockrl.util.jsonio import write_json
from rockrl.task.reward import CurriculumSchedule
from rockrl.util.stats import EpisodeWindow
from rockrl.util.tracking import Trackers
from rockrl.sim.excavator import CYLINDERS
from rockrl.sim.world import FAULT_KINDS, fault_kind_counts

# s from the rockrl package's import to the end of this module's (torch, TorchRL, Warp): part of the start-up of the
# process's first run only (popped by it)
_IMPORT_S = [time.perf_counter() - rockrl.IMPORTED_AT]

# simulator faults (rockrl.sim.world.FAULT_KINDS): per iteration, the episodes that ended in it with a fault of each
# kind (fault_episodes: of any kind), read from the episode record (its fault_flags, OR-ed on the device)
FAULT_COLUMNS = ("fault_episodes",) + tuple(f"fault_episodes_{k}" for k in FAULT_KINDS)

# the reward term by term (rockrl.task.env: per-episode sums term_<name>, the paper's return with the energy read as power
# and literally), averaged over the episode window as ep_<key> in metrics.csv and TensorBoard
TERM_KEYS = ("term_distance_x", "term_distance_z", "term_energy", "term_action_rate", "term_tilt", "term_goal",
             "term_failure", "term_shaping", "term_energy_literal", "term_energy_power", "return_paper",
             "return_paper_literal")
EPISODE_KEYS = ("success", "ever_success", "return", "length", "time_to_goal", "max_tilt", "rock_thrown", "energy",
                *TERM_KEYS)
CSV_COLUMNS = ("iteration", "frames", "wall_s", "env_steps_per_s", "episodes", "success_rate", "ever_success_rate",
               "return_mean", "length_mean", "time_to_goal", "max_tilt", "rock_thrown_rate", "energy",
               "loss_objective", "loss_critic", "loss_entropy", "loss_aux", "loss_bounds", "guidance_coef", "entropy",
               "kl_approx", "clip_fraction", "explained_variance", "grad_norm", "grad_norm_actor", "grad_norm_critic",
               "lr", "action_std", "action_std_p90", *(f"action_std_{c}" for c in CYLINDERS),
               "action_std_before_throw", "action_std_after_throw", "after_throw_share", "mean_beyond_bounds",
               "val_success", "val_return",
               *(f"ep_{k}" for k in TERM_KEYS)) + FAULT_COLUMNS


def std_columns(actor, data) -> dict[str, float]:
    """metrics.csv's action_std, action_std_p90 and action_std_<cylinder> (rockrl.learn.ppo.action_std_spread) of a
    rollout."""
    spread = P.action_std_spread(actor, data)
    per_dim = spread["per_dim"] or [float("nan")] * len(CYLINDERS)
    return {"action_std": spread["mean"], "action_std_p90": spread["p90"],
            **{f"action_std_{c}": v for c, v in zip(CYLINDERS, per_dim)}}


class ThrowTracker:
    """Per env, whether the rock of its current episode has been thrown (the rollout's ("next", "raw",
    "rock_thrown_speed") above task.rock_thrown_speed at an earlier step: the env's own ``rock_thrown`` criterion),
    carried from batch to batch, so a step of a batch can be told to come after a throw in an earlier one. In such a
    state no command changes the return; a std per state drifts there (RESULTS.md, run G)."""

    def __init__(self, thrown_speed: float):
        self.thrown_speed = float(thrown_speed)
        self.thrown = None  # [envs] bool, for the current episodes

    def after_throw(self, data) -> torch.Tensor | None:
        """[envs, steps] bool for the collected batch ``data`` (env dims first, time last): the step acts from a
        state after its episode's rock was thrown. None where the batch has no rock_thrown_speed."""
        key = ("next", "raw", "rock_thrown_speed")
        if key not in data.keys(True):
            return None
        fast = data.get(key)[..., 0] > self.thrown_speed
        done = data.get(("next", "done"))[..., 0]
        fast, done = fast.reshape(-1, fast.shape[-1]), done.reshape(-1, done.shape[-1])
        if self.thrown is None or self.thrown.shape[0] != fast.shape[0]:
            self.thrown = torch.zeros(fast.shape[0], dtype=torch.bool, device=fast.device)
        flags, state = [], self.thrown
        for t in range(fast.shape[1]):
            flags.append(state)
            state = (state | fast[:, t]) & ~done[:, t]  # a done step's next state is a fresh episode's
        self.thrown = state
        return torch.stack(flags, dim=1).reshape(data.get(key).shape[:-1])


def throw_std_columns(actor, data, after_throw) -> dict[str, float]:
    """metrics.csv's action_std_before_throw / _after_throw (the mean std the policy sampled with, over the rollout's
    steps from a state before / after its episode's throw, all cylinders; nan where there is none) and
    after_throw_share (the share of the rollout's steps after a throw)."""
    nan = float("nan")
    if after_throw is None:
        return {"action_std_before_throw": nan, "action_std_after_throw": nan, "after_throw_share": nan}
    scale = P.sampled_scale(actor, data)
    share = float(after_throw.float().mean())
    if scale is None:
        return {"action_std_before_throw": nan, "action_std_after_throw": nan, "after_throw_share": share}
    if scale.ndim == 1:  # one std for every state (ppo.std_mode=global)
        scale = scale.expand(*after_throw.shape, scale.shape[-1])
    mean = lambda m: float(scale[m].mean()) if bool(m.any()) else nan  # noqa: E731
    return {"action_std_before_throw": mean(~after_throw), "action_std_after_throw": mean(after_throw),
            "after_throw_share": share}


def fault_columns(fault_flags) -> dict[str, int]:
    """The FAULT_COLUMNS of the episodes whose ``fault_flags`` (episode record) are given."""
    c = fault_kind_counts(np.asarray(fault_flags) if fault_flags is not None else np.zeros(0))
    return {"fault_episodes": c["any"], **{f"fault_episodes_{k}": c[k] for k in FAULT_KINDS}}


def fault_postfix(totals: dict[str, int]) -> dict[str, str]:
    """The progress bar's fault entry: {} while the run has none, else {"faults": "N (kind n, ...)"}."""
    if not totals.get("fault_episodes"):
        return {}
    kinds = ", ".join(f"{k} {totals[f'fault_episodes_{k}']}" for k in FAULT_KINDS if totals.get(f"fault_episodes_{k}"))
    return {"faults": f"{totals['fault_episodes']} ({kinds})"}


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def load_weights(state: dict, source, actor, critic, optimizer=None) -> None:
    """Policy and value weights (and the optimizer state, to resume) from checkpoint ``state`` read from
    ``source``; a CheckpointError naming it when the networks differ from the config's."""
    try:
        actor.load_state_dict(state["policy"])
        critic.load_state_dict(state["value"])
        if optimizer is not None:
            optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{source}: networks do not match the config ({(str(exc).splitlines() or [''])[0]})") from None


def refuse_overwrite(cfg: DictConfig, run_dir: str | Path, remove: bool = False) -> None:
    """A new run (no ``resume=``) does not replace another run's checkpoint unless ``overwrite=true``; with it (and
    ``remove``: the rank that writes), the old run's checkpoints/ and tb/ are removed (metrics.csv and config.yaml
    are rewritten)."""
    run_dir = Path(run_dir)
    last = run_dir / "checkpoints" / "last.pt"
    if cfg.resume or not last.is_file():
        return
    if not cfg.overwrite:
        raise ConfigError(f"{run_dir}: holds another run's checkpoint ({last}); continue that run with "
                          f"resume={run_dir}, or start over in this dir with overwrite=true")
    for sub in ("checkpoints", "tb") if remove else ():
        shutil.rmtree(run_dir / sub, ignore_errors=True)


def resumed_run_dir(resume: str | Path) -> Path:
    """The run dir a ``resume=`` value names (a run dir, or a checkpoint file in its checkpoints/)."""
    resume = Path(str(resume))
    return resume.parent.parent if resume.suffix == ".pt" else resume


def merge_resumed_config(saved: dict, composed: DictConfig, overrides: list[str], saved_choices: dict) -> DictConfig:
    """The saved run config with the command line's single-key overrides applied on top."""
    cfg = from_container(saved)
    groups = _group_names() | {"scenario"}
    device_overridden = False
    for raw in overrides:
        key, _, value = raw.lstrip("+~").partition("=")
        if key == "resume" or key.startswith("hydra"):
            continue
        if key in groups:
            if saved_choices.get(key) != value:
                raise ConfigError(f"{key}: cannot change a config group when resuming (the run used "
                                  f"{key}={saved_choices.get(key)}); override single keys instead")
            continue
        device_overridden |= key in ("device", "sim.device")
        OmegaConf.update(cfg, key, OmegaConf.select(composed, key), force_add=True)
    with open_dict(cfg):
        if not device_overridden:  # the machine may differ from the one that wrote the checkpoint
            cfg.device = "auto"
            cfg.sim.device = "auto"
        if "distributed" in composed:  # so may the number of GPUs
            cfg.distributed = composed.distributed
        cfg.resume = composed.resume
    return validate(cfg)


class MetricsCSV:
    """metrics.csv in the run dir; on resume, rows logged after the checkpoint are dropped first."""

    def __init__(self, path: Path, keep_until_iteration: int | None):
        self.path = path
        rows = []
        if keep_until_iteration is not None and path.is_file():
            with open(path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(float(r["iteration"])) <= keep_until_iteration]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore").writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


class Validation:
    """The deterministic policy on fixed episodes every logger.validate_interval iterations (off at 0).

    An env of its own (logger.validate_envs envs, the training config otherwise) is re-seeded with
    logger.validate_seed before each validation, so every validation plays the same validate_episodes episodes
    (rocks, goals, beds), none of training's. The actor acts with its mean, as rockrl.evaluate runs it. ``best`` is
    the best (success, mean return) so far; a checkpoint carries it, so a resumed run keeps comparing against it."""

    def __init__(self, cfg: DictConfig, make_env: Callable, actor, best: dict | None = None):
        log = cfg.logger
        self.interval, self.episodes, self.seed = (int(log.validate_interval), int(log.validate_episodes),
                                                   int(log.validate_seed))
        base = make_env(with_num_envs(cfg, int(log.validate_envs)))
        self.env = P.make_policy_env(base, cfg.ppo)
        P.add_recurrent_primers(self.env, actor)
        self.actor, self.task, self.dt = actor, cfg.task, 1.0 / float(cfg.sim.control_hz)
        self.best = dict(best) if best else {"success": -1.0, "return": -math.inf, "iteration": -1}

    def due(self, iteration: int) -> bool:
        return iteration % self.interval == 0

    def __call__(self, iteration: int) -> tuple[float, float, bool]:
        """(success rate, mean return, whether it beats the best so far: then it becomes the best)."""
        from rockrl.evaluate import run_episodes

        self.env.set_seed(self.seed)
        rows, _ = run_episodes(self.env, self.actor, self.episodes, self.task, self.dt, record_envs=0)
        success = float(np.mean([r["success"] for r in rows]))
        ret = float(np.mean([r["return"] for r in rows]))
        better = (success, ret) > (self.best["success"], self.best["return"])
        if better:
            self.best = {"success": success, "return": ret, "iteration": int(iteration)}
        return success, ret, better

    def close(self) -> None:
        self.env.close()


def count_env_steps(env, on_step: Callable[[], None]) -> None:
    """Call ``on_step()`` after every step of ``env``'s base env (the progress bar moves while a batch is collected,
    not only when it is complete)."""
    base = getattr(env, "base_env", env)
    inner = base._step

    def _step(tensordict):
        out = inner(tensordict)
        on_step()
        return out

    base._step = _step


def episodes_in(data) -> dict[str, np.ndarray]:
    """Per-episode info of the episodes that ended in this rollout (("next","episode",...) at done), less the first
    episodes that ppo.stagger_episodes cut short (episode info ``staggered``): they are no outcome of the task."""
    done = data.get(("next", "done")).reshape(data.shape)
    if not bool(done.any()) or ("next", "episode") not in data.keys(include_nested=True):
        return {}
    ep = data.get(("next", "episode"))[done]
    out = {k: ep.get(k).float().reshape(-1).cpu().numpy() for k in EPISODE_KEYS + ("fault_flags",) if k in ep.keys()}
    if "staggered" in ep.keys():  # a staggered first episode is no outcome of the task (its faults still count)
        keep = ep.get("staggered").reshape(-1).cpu().numpy() < 0.5
        out = {k: (v if k == "fault_flags" else v[keep]) for k, v in out.items()}
    return out


# ---------------------------------------------------------------------------------------------------------------
# The parts of a training run, in the order train() uses them:
#   open_run          the run-dir contract, the resumed config, the run-time config, config.yaml
#   restore_progress  counters, episode window and RNG streams of a resumed run (seeding of a fresh one)
#   make_training_env the env (seeded, staggered, curriculum)
#   make_networks     actor, critic (init_from / demonstrations / resumed weights), loss, optimizer
#   setup_run         all of these, validation, RunLog, Checkpointer and collector: a TrainingRun
#   TrainingRun.iterate   one iteration on a collected batch (PPO update): the metrics row
#   TrainingRun.record    validation, wall-clock snapshots, the row logged, the periodic checkpoint
#   finish            the last checkpoint (or the Ctrl-C one, exit 130), plots, the summary
# ---------------------------------------------------------------------------------------------------------------


class RunLog:
    """What a run reports: metrics.csv, TensorBoard (tb/, steps are frames; finite numbers only), the progress bar
    and the run's fault totals (this process's, for the bar and the summary). Rank 0 writes files; ``log(row)``
    every iteration (the files get every logger.log_interval-th row and the last)."""

    def __init__(self, run_dir: Path, log: DictConfig, main: bool, resumed_at: int | None, frames: int,
                 total_iterations: int, tracker_state: dict | None = None):
        self.interval, self.total_iterations = int(log.log_interval), total_iterations
        # W&B / MLflow beside the files (logger.trackers; rank 0): the same rows, the config once per run
        self.trackers = Trackers(log, run_dir, run_dir.name, tracker_state, enabled=main)
        self.show_bar = bool(log.progress_bar and main)
        self.csv = MetricsCSV(run_dir / "metrics.csv", resumed_at) if log.csv and main else None
        self.writer = None
        if log.tensorboard and main:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=frames + 1 if resumed_at is not None else None)
        self.bar = None
        self.fault_totals: dict[str, int] = {}  # fault episodes of this process's run so far, by column

    def open_bar(self, env, total_frames: int, frames: int, frames_per_step: int) -> None:
        """The progress bar (stderr), moved by every step of ``env`` (``frames_per_step``: its envs x ranks)."""
        from tqdm import tqdm

        self.bar = tqdm(total=total_frames, initial=frames, unit="step", dynamic_ncols=True,
                        disable=not self.show_bar, file=sys.stderr, desc="collecting")
        count_env_steps(env, lambda: self.bar.update(frames_per_step))  # moves within an iteration

    def updating(self, frames: int) -> None:
        """The batch is collected (``frames`` so far): the bar shows the PPO update."""
        self.bar.n = frames
        self.bar.set_description_str("PPO update")

    def log(self, row: dict, val_best: dict | None = None) -> None:
        """One iteration's metrics row (CSV_COLUMNS): fault totals, metrics.csv and TensorBoard when due, the bar."""
        for k in FAULT_COLUMNS:
            if k in row:
                self.fault_totals[k] = self.fault_totals.get(k, 0) + row[k]
        iteration, frames = row["iteration"], row["frames"]
        if iteration % self.interval == 0 or iteration == self.total_iterations:
            if self.csv:
                self.csv.write(row)
            if self.writer:
                for k, v in row.items():
                    if k not in ("iteration", "frames") and isinstance(v, (int, float)) and math.isfinite(v):
                        self.writer.add_scalar(f"train/{k}", v, frames)
            if self.trackers:
                self.trackers.log_row(row, frames)
        if self.bar is None:
            return
        self.bar.n = frames  # (the per-step updates counted this rank's steps x ranks)
        self.bar.set_description_str("collecting", refresh=False)
        val = {"val": f"{val_best['success']:.2f}@{val_best['iteration']}"} if val_best else {}
        self.bar.set_postfix(sps=f"{row['env_steps_per_s']:.0f}", success=f"{row['success_rate']:.2f}",
                             ret=f"{row['return_mean']:.1f}", **val, **fault_postfix(self.fault_totals))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.writer:
            self.writer.close()
        if self.trackers:
            self.trackers.close()


class Checkpointer:
    """checkpoints/ of the run dir: last.pt, best.pt (and best.json) after a best validation, wall_<s>s.pt once the
    run's wall clock passes each logger.checkpoint_wall_s mark, warm_start.pt. Rank 0 writes (atomically:
    rockrl.util.checkpoint.save_checkpoint); with K ranks a collective save (all ranks call) also stores every
    rank's RNG state and weight digest (equal digests = the ranks hold the same weights).

    ``weights()`` gives {"policy", "value"} state dicts, ``contents(extra)`` the rest of a checkpoint with the
    entries ``extra`` (per rank, best validation) in it (rank 0 only), ``val_best()`` the best validation so far
    (None without validation)."""

    def __init__(self, run_dir: Path, dist: D.DistContext, weights: Callable[[], dict],
                 contents: Callable[[dict], dict],
                 val_best: Callable[[], dict | None] = lambda: None, wall_marks=()):
        self.run_dir, self.dist = run_dir, dist
        self.weights, self.contents, self.val_best = weights, contents, val_best
        self.last = run_dir / "checkpoints" / "last.pt"
        self.wall_marks = sorted(int(m) for m in (wall_marks or []))

    def save(self, collective: bool = True, path: Path | None = None) -> Path:
        """Write ``path`` (default last.pt) on rank 0; returns the path (on every rank)."""
        path = self.last if path is None else path
        state = self.weights()
        extra = {}
        if self.dist.active and collective:
            extra["rng_ranks"] = D.gather_objects(self.dist, rng_state())
            extra["rank_param_digests"] = D.gather_objects(self.dist, D.parameter_digest(state["policy"],
                                                                                         state["value"]))
        best = self.val_best()
        if best is not None:
            extra["val_best"] = best
        if not self.dist.is_main:
            return path
        return save_checkpoint(path, {**state, **self.contents(extra)})

    def save_best(self, best: dict, frames: int) -> None:
        """After a validation that beat the best so far: best.pt and best.json."""
        self.save(collective=False, path=self.last.with_name("best.pt"))
        if self.dist.is_main:
            write_json(self.run_dir / "best.json", {**best, "frames": frames})

    def save_wall_snapshots(self, wall_s: float) -> None:
        """wall_<mark>s.pt for each mark that ``wall_s`` has passed and that has none yet."""
        for mark in self.wall_marks:
            snapshot = self.last.with_name(f"wall_{mark}s.pt")
            if wall_s >= mark and not snapshot.exists():
                self.save(collective=False, path=snapshot)

    def save_warm_start(self) -> None:
        """After the demonstration warm start (minutes): last.pt (resume from iteration 0) and a copy of it,
        warm_start.pt (the cloned policy before PPO, to evaluate it alone)."""
        path = self.save()
        if self.dist.is_main:
            shutil.copy2(path, path.with_name("warm_start.pt"))


def open_run(cfg: DictConfig, run_dir: str | Path, dist: D.DistContext, overrides: list[str] | None
             ) -> tuple[DictConfig, Path, dict | None, dict | None]:
    """The run-dir contract and the run's config: (cfg, run_dir, resumed checkpoint, init_from checkpoint).

    Rank 0's run dir for all ranks; a new run refuses another run's dir (overwrite=true: clears it); ``resume=``
    reads the checkpoint and merges its saved config with the command line's; the run-time config (device per
    rank); ``init_from=`` read (before any write); rank 0 writes config.yaml."""
    run_dir = Path(D.broadcast_object(dist, str(run_dir)))  # rank 0's (torchrun: Hydra dirs may differ)
    refuse_overwrite(cfg, run_dir, remove=dist.is_main)  # every rank sees the same files: all stop, or none
    ckpt = None
    if cfg.resume:
        # (checked on the command line's config: a resumed fine-tuning run carries its init_from in the saved one)
        require(not cfg.init_from, "init_from", "cannot be combined with resume (a resumed run continues "
                "from its own checkpoint)", cfg.init_from)
        resume = Path(str(cfg.resume))
        ckpt = load_checkpoint(resume)
        run_dir = resumed_run_dir(resume)
        cfg = merge_resumed_config(ckpt["config"], cfg, list(overrides or []), ckpt.get("choices") or {})
    if dist.active:
        with open_dict(cfg):
            cfg.device = D.rank_device(cfg.device, dist.local_rank, dist.world_size)
    cfg = resolve_runtime(cfg, world_size=dist.world_size)
    init = load_checkpoint(cfg.init_from) if ckpt is None and cfg.init_from else None  # (before any write)
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    return cfg, run_dir, ckpt, init


def restore_progress(cfg: DictConfig, dist: D.DistContext, ckpt: dict | None, window: EpisodeWindow
                     ) -> tuple[int, int]:
    """(iteration, frames) of the run so far: a resumed run's counters, episode window and RNG streams (per rank
    where the checkpoint has this many; fresh streams for ranks it lacks); a fresh run is seeded (cfg.seed + rank)."""
    if ckpt is None:
        seed_everything(int(cfg.seed) + dist.rank)
        return 0, 0
    iteration, frames = int(ckpt["iteration"]), int(ckpt["frames"])
    if "episode_window" in ckpt:
        window.load_state_dict(ckpt["episode_window"])
    per_rank = ckpt.get("rng_ranks")
    if per_rank is not None and len(per_rank) == dist.world_size:
        set_rng_state(per_rank[dist.rank])
    elif dist.is_main:
        set_rng_state(ckpt["rng"])
    else:  # resumed with more ranks than saved: fresh streams for the new ones
        seed_everything(int(cfg.seed) + dist.rank + 1_000_003 * iteration)
    return iteration, frames


def make_training_env(cfg: DictConfig, dist: D.DistContext, make_env: Callable, iteration: int, frames: int):
    """(env, curriculum): the policy env, seeded per rank and iteration (fresh episodes after a resume), its first
    episodes staggered (ppo.stagger_episodes), the goal tolerance of the curriculum at ``frames`` (task.curriculum)."""
    ppo = cfg.ppo
    env = P.make_policy_env(make_env(cfg), ppo)
    env.set_seed(int(cfg.seed) + dist.rank + 1_000_003 * iteration)  # fresh episodes after a resume, per rank
    if bool(ppo.stagger_episodes):  # desynchronised first episodes (also after a resume: it resets all)
        require(callable(getattr(env.base_env, "stagger_first_episodes", None)), "ppo.stagger_episodes",
                f"the env ({type(env.base_env).__name__}) has no stagger_first_episodes(generator) method")
        env.base_env.stagger_first_episodes(
            torch.Generator().manual_seed(int(cfg.seed) + dist.rank + 1_000_003 * iteration + 7_777))
    # --- goal-tolerance curriculum (task.curriculum, off by default): set once per batch ---
    curriculum = CurriculumSchedule.from_cfg(cfg.task)
    if curriculum is not None:
        env.base_env.set_goal_tolerance(curriculum(frames))
    return env, curriculum


def burn_in_batches(cfg: DictConfig, frames_per_batch: int) -> int:
    """Batches a resumed run collects before its first update (ppo.resume_burn_in with ppo.stagger_episodes): one
    horizon of steps, rounded up to whole batches.

    Why: a resume resets every env at once, so without it the first updates would see only the first steps of the
    episodes, then only the next ones, ... (a policy that has learned the late phases of the task forgets them: on a
    from-scratch H100 run the success fell from 0.3-0.5 to ~0 after each resume and took ~20 iterations to recover).
    The staggered first episodes end at uniform steps in [1, horizon], so after one horizon every env is at a uniform
    phase of its episode again, as in an uninterrupted run."""
    ppo = cfg.ppo
    if not (bool(ppo.resume_burn_in) and bool(ppo.stagger_episodes)):
        return 0
    steps_per_env = max(1, int(frames_per_batch) // int(cfg.sim.num_envs))
    return math.ceil(int(cfg.task.horizon) / steps_per_env)


def make_networks(cfg: DictConfig, run_dir: Path, dist: D.DistContext, make_env: Callable, env, obs_dim: int,
                  action_dim: int, ckpt: dict | None, init: dict | None):
    """(actor, critic, loss, advantage, optimizer, demo_stats): the networks for ``env``, with their first weights
    (in this order): init_from's (fine-tuning), or the demonstration warm start (rank 0 writes demo_init.json),
    broadcast from rank 0; the loss and optimizer; a resumed run's weights and optimizer state."""
    ppo, device = cfg.ppo, torch.device(cfg.device)
    actor = P.make_actor(obs_dim, action_dim, ppo, device)
    critic = P.make_critic(obs_dim, ppo, device)
    P.add_recurrent_primers(env, actor, critic)
    demo_stats = None
    if init is not None:  # fine-tune: the weights of another run (e.g. assets/policies/rockrl_ppo.pt), nothing else
        load_weights(init, cfg.init_from, actor, critic)
    if ckpt is None and init is None and demos.enabled(ppo):  # warm start from the scripted controller (rockrl.learn.demos)
        demo_stats = demos.warm_start(actor, critic, cfg, make_env, device)
        if dist.is_main:
            write_json(run_dir / "demo_init.json", demo_stats)
    D.broadcast_parameters(dist, actor, critic)  # one initial policy for all ranks
    loss, advantage = P.make_loss(actor, critic, ppo)
    optimizer = P.make_optimizer(loss, ppo)
    if ckpt is not None:
        load_weights(ckpt, cfg.resume, actor, critic, optimizer)
    return actor, critic, loss, advantage, optimizer, demo_stats


@dataclass
class TrainingRun:
    """One training process's run, set up by :func:`setup_run`: what the loop reads and updates."""

    cfg: DictConfig
    run_dir: Path
    dist: D.DistContext
    choices: dict  # config-group choices of the run (a resumed run keeps those it was started with)
    iteration: int
    frames: int
    total_iterations: int
    window: EpisodeWindow
    env: object
    actor: object
    critic: object
    loss: object
    advantage: object
    optimizer: object
    obs_dim: int
    action_dim: int
    curriculum: CurriculumSchedule | None
    validation: Validation | None
    demo_stats: dict | None
    log: RunLog | None = None
    checkpoints: Checkpointer | None = None
    collector: object = None
    buffer: object = None
    grad_sync: object = None
    seq_len: int | None = None
    wall0: float = 0.0  # wall clock of the run before this process: the resumed run's, or the warm start's
    start: float = 0.0  # perf_counter() at the start of this process's loop
    startup_s: list = field(default_factory=list)  # s before the first iteration, per process of the run (resumes)
    t_iter: float = 0.0  # perf_counter() at the end of the last iteration
    burn_in_batches: int = 0  # batches a resumed run still collects without an update (ppo.resume_burn_in)
    burn_in_faults: list = field(default_factory=list)  # their episodes' fault flags, for the next row
    throws: ThrowTracker | None = None  # which rollout steps come after their episode's throw (ThrowTracker)

    def wall_s(self) -> float:
        return self.wall0 + time.perf_counter() - self.start

    def weights(self) -> dict:
        return {"policy": self.actor.state_dict(), "value": self.critic.state_dict()}

    def contents(self, extra: dict) -> dict:
        """A checkpoint's entries besides the weights, ``extra`` (:class:`Checkpointer`) among them."""
        return {"optimizer": self.optimizer.state_dict(), "frames": self.frames, "iteration": self.iteration,
                "rng": rng_state(), "episode_window": self.window.state_dict(), "config": to_container(self.cfg),
                "choices": self.choices, "world_size": self.dist.world_size, **extra, "obs_dim": self.obs_dim,
                "action_dim": self.action_dim, "wall_s": self.wall_s(), "startup_s": list(self.startup_s),
                "trackers": self.log.trackers.state_dict()}

    def iterate(self, data) -> dict:
        """One iteration on the collected batch ``data``: counters, curriculum, the batch's episodes into the window,
        the PPO update (all ranks: gradients averaged); returns the metrics row (CSV_COLUMNS, less validation)."""
        ppo, dist, window = self.cfg.ppo, self.dist, self.window
        batch_frames = D.sum_over_ranks(dist, int(data.numel()))  # env steps of all ranks
        self.frames += batch_frames
        self.iteration += 1
        frames = self.frames
        if self.curriculum is not None:  # --- curriculum: the next batch uses the tolerance at `frames` ---
            self.env.base_env.set_goal_tolerance(self.curriculum(frames))
        local = episodes_in(data)
        if self.burn_in_faults:  # the burn-in's fault episodes are counted in the first row after it
            local["fault_flags"] = np.concatenate([*self.burn_in_faults, local.get("fault_flags", np.zeros(0))])
            self.burn_in_faults = []
        eps = D.gather_episodes(dist, local)
        faults = fault_columns(eps.pop("fault_flags", None))
        if eps:
            window.add(**eps)
        self.log.updating(frames)
        coef = demos.guidance_coef(ppo, frames - batch_frames)
        aux = (lambda b, c=coef: c * demos.expert_loss(self.actor, b)) if coef > 0 else None
        stats = P.ppo_update(data, self.loss, self.advantage, self.optimizer, self.buffer, ppo,
                             P.lr_at(ppo, frames - batch_frames), seq_len=self.seq_len, grad_sync=self.grad_sync,
                             aux_loss=aux)
        stats["guidance_coef"] = coef
        stats = D.mean_over_ranks(dist, stats)
        self.collector.update_policy_weights_()
        now = time.perf_counter()
        sps = batch_frames / max(now - self.t_iter, 1e-9)
        self.t_iter = now
        return {"iteration": self.iteration, "frames": frames, "wall_s": self.wall0 + now - self.start,
                "env_steps_per_s": sps, "episodes": window.total, "success_rate": window.mean("success"),
                "ever_success_rate": window.mean("ever_success"), "return_mean": window.mean("return"),
                "length_mean": window.mean("length"), "time_to_goal": window.mean("time_to_goal"),
                "max_tilt": window.mean("max_tilt"), "rock_thrown_rate": window.mean("rock_thrown"),
                "energy": window.mean("energy"), "lr": P.lr_at(ppo, frames - batch_frames),
                **std_columns(self.actor, data),
                **throw_std_columns(self.actor, data, self.after_throw(data)),
                **{f"ep_{k}": window.mean(k) for k in TERM_KEYS},
                **stats, **faults}  # (stats' lr, where ppo.lr_schedule=adaptive_kl, is the lr the update ended at)

    def after_throw(self, data):
        """:meth:`ThrowTracker.after_throw` of this run's tracker (made at the first batch)."""
        if self.throws is None:
            self.throws = ThrowTracker(self.cfg.task.rock_thrown_speed)
        return self.throws.after_throw(data)

    def burn_in(self, data) -> None:
        """A burn-in batch of a resumed run (:func:`burn_in_batches`): collected with the restored policy and not
        trained on; its episodes are left out of the statistics (they are the early ends of the first episodes after
        the reset, mostly failures), their faults are kept for the next row."""
        flags = episodes_in(data).get("fault_flags")
        if flags is not None and len(flags):
            self.burn_in_faults.append(flags)
        self.after_throw(data)  # the tracker follows the episodes through the burn-in too
        self.burn_in_batches -= 1
        self.t_iter = time.perf_counter()  # the first update's env_steps_per_s measures its own batch

    def record(self, row: dict) -> None:
        """After an iteration: validation when due (best.pt on a better one), wall-clock snapshots, the row logged,
        last.pt every logger.checkpoint_interval iterations (collective)."""
        v = self.validation
        if v is not None and v.due(self.iteration):
            row["val_success"], row["val_return"], best = v(self.iteration)
            if best:
                self.checkpoints.save_best(v.best, self.frames)
        self.checkpoints.save_wall_snapshots(row["wall_s"])
        self.log.log(row, v.best if v is not None else None)
        if self.iteration % int(self.cfg.logger.checkpoint_interval) == 0:
            self.checkpoints.save()

    def stop(self) -> None:
        """The loop is over (done or interrupted): bar, collector, validation env, TensorBoard closed."""
        if self.log is not None:
            self.log.close()
        if self.collector is not None:
            self.collector.shutdown()
        if self.validation is not None:
            self.validation.close()


def setup_run(cfg: DictConfig, run_dir: str | Path, dist: D.DistContext, make_env: Callable | None = None,
              overrides: list[str] | None = None, choices: dict | None = None) -> TrainingRun:
    """Everything the loop needs, in this order (the RNG streams depend on it): the run dir and config
    (:func:`open_run`), the progress so far (:func:`restore_progress`), the env (seeded per rank and iteration,
    staggered, curriculum), the networks (init_from weights, or the demonstration warm start; broadcast from rank 0),
    loss and optimizer (a resumed run's weights and optimizer state), validation (rank 0), RunLog, the start line,
    the collector, the progress bar, and after a warm start its checkpoint."""
    t_setup = time.perf_counter()
    cfg, run_dir, ckpt, init = open_run(cfg, run_dir, dist, overrides)
    make_env = make_env or load_callable(cfg.env_factory, "env_factory")
    main = dist.is_main
    ppo, log = cfg.ppo, cfg.logger
    fpb = int(ppo.frames_per_batch)  # per rank
    total_iterations = math.ceil(int(ppo.total_steps) / (fpb * dist.world_size))
    window = EpisodeWindow(int(log.episode_window))
    iteration, frames = restore_progress(cfg, dist, ckpt, window)

    env, curriculum = make_training_env(cfg, dist, make_env, iteration, frames)
    obs_dim = int(env.observation_spec[P.policy_in_key(ppo)].shape[-1])
    action_dim = int(env.action_spec.shape[-1])
    actor, critic, loss, advantage, optimizer, demo_stats = make_networks(cfg, run_dir, dist, make_env, env, obs_dim,
                                                                          action_dim, ckpt, init)

    # validation (logger.validate_interval): rank 0 only; the other ranks wait for it at the next gradient sync
    validation = (Validation(cfg, make_env, actor, (ckpt or {}).get("val_best"))
                  if int(log.validate_interval) > 0 and main else None)
    run = TrainingRun(cfg=cfg, run_dir=run_dir, dist=dist,
                      choices=dict(ckpt.get("choices") or {}) if ckpt is not None else dict(choices or {}),
                      iteration=iteration, frames=frames, total_iterations=total_iterations, window=window, env=env,
                      actor=actor, critic=critic, loss=loss, advantage=advantage, optimizer=optimizer,
                      obs_dim=obs_dim, action_dim=action_dim, curriculum=curriculum, validation=validation,
                      demo_stats=demo_stats)
    run.checkpoints = Checkpointer(run_dir, dist, run.weights, run.contents,
                                   lambda: validation.best if validation is not None else None,
                                   log.checkpoint_wall_s)
    run.log = RunLog(run_dir, log, main, iteration if ckpt is not None else None, frames, total_iterations,
                     (ckpt or {}).get("trackers"))
    if run.log.trackers and ckpt is None:
        run.log.trackers.log_config(to_container(cfg))

    remaining = total_iterations - iteration
    if main:
        ranks = f" x {dist.world_size} ranks ({dist.backend})" if dist.active else ""
        say(f"rockrl.train: run dir {run_dir} | device {cfg.device} | {cfg.sim.num_envs} envs{ranks} | "
            f"{fpb * dist.world_size} frames/iteration | iteration {iteration}/{total_iterations} | "
            f"scenario {cfg.scenario.name}")
    run.seq_len = P.sequence_length(ppo, fpb // int(cfg.sim.num_envs))
    device = torch.device(cfg.device)
    run.buffer = P.make_minibatch_buffer(fpb, ppo, device, run.seq_len)
    run.grad_sync = D.make_grad_sync(dist)
    policy = P.collection_policy(actor, critic, ppo)
    if demos.guidance_enabled(ppo):  # the controller labels the visited states in shadow (ppo.guidance)
        policy = demos.guided_policy(policy, env.base_env, cfg)
    run.burn_in_batches = burn_in_batches(cfg, fpb) if ckpt is not None and remaining > 0 else 0
    run.collector = (P.make_collector(env, policy, fpb, (max(remaining, 1) + run.burn_in_batches) * fpb, device)
                     if remaining > 0 else None)

    run.log.open_bar(env, total_iterations * fpb * dist.world_size, frames, int(cfg.sim.num_envs) * dist.world_size)
    if run.burn_in_batches and main:
        say(f"resumed: {run.burn_in_batches} batches of burn-in with the restored policy before the first update "
            f"(ppo.resume_burn_in; they are not trained on)")
    run.start = time.perf_counter()
    # the start-up this process spent before its first iteration (imports, env and bed bank, Warp kernels, networks,
    # collector; a warm start's demonstrations are in wall_s instead): wall_s does not count it
    startup = run.start - t_setup + (_IMPORT_S.pop() if _IMPORT_S else 0.0)
    run.startup_s = [*((ckpt or {}).get("startup_s") or []), startup]
    if main:
        say(f"start-up {startup:.1f} s before the first iteration (imports, env, networks, collector); wall_s counts "
            f"from here")
    run.wall0 = float(ckpt.get("wall_s", 0.0)) if ckpt is not None else (demo_stats or {}).get("total_s", 0.0)
    if demo_stats is not None:
        run.checkpoints.save_warm_start()
    run.t_iter = time.perf_counter()
    return run


def finish(run: TrainingRun, interrupted: bool) -> dict:
    """The last checkpoint (after Ctrl-C: rank 0's alone, then exit 130), plots, the closing lines; the summary."""
    path = run.checkpoints.save(collective=not interrupted)  # after Ctrl-C the other ranks may be gone
    main, run_dir, window = run.dist.is_main, run.run_dir, run.window
    if interrupted:
        if main:
            say(f"interrupted at iteration {run.iteration}: checkpoint {path} (continue with resume={run_dir})")
        run.env.close()
        raise SystemExit(130)
    run.env.close()
    D.shutdown(run.dist)
    if run.cfg.logger.plots and run.log.csv and (run_dir / "metrics.csv").is_file():
        from rockrl.viz.plots import plot_training_curves

        plot_training_curves(run_dir / "metrics.csv", run_dir / "training_curves.png")
    summary = {"run_dir": str(run_dir), "frames": run.frames, "iteration": run.iteration, "checkpoint": str(path),
               "success_rate": window.mean("success"), "return_mean": window.mean("return"),
               "episodes": window.total, "fault_episodes": run.log.fault_totals.get("fault_episodes", 0)}
    if main:
        say(f"done: {run.frames} frames, {run.iteration} iterations, success {summary['success_rate']:.3f} "
            f"(last {window.size} episodes), checkpoint {path}")
        say(f"wrote {', '.join(str(run_dir / a) for a in written_artefacts(run_dir))}")
    return summary


def train(cfg: DictConfig, run_dir: str | Path, make_env: Callable | None = None,
          overrides: list[str] | None = None, choices: dict | None = None) -> dict:
    """Train PPO with ``cfg``; returns a summary dict (run_dir, frames, iteration, checkpoint, ...).

    ``make_env(cfg) -> EnvBase`` defaults to cfg.env_factory (``rockrl.task.env:make_env``). ``overrides``/``choices`` are the
    command line's (Hydra) overrides and group choices, used to resume (``cfg.resume``).
    With ``distributed.enabled`` (and no torchrun environment) this spawns the ranks (rockrl.learn.distributed.launch)
    and returns rank 0's summary; under torchrun each rank calls this and only rank 0 writes files.
    Ctrl-C: a checkpoint, then SystemExit(130).
    """
    validate(cfg)
    if cfg.scenario.name == "all":
        raise ConfigError("scenario: all is for rockrl.evaluate; train one scenario per run (or sweep with -m)")
    if D.launched_ranks() is None:
        refuse_overwrite(cfg, run_dir)  # before spawning ranks or building anything
    if cfg.distributed.enabled and D.launched_ranks() is None \
            and D.nproc_from(cfg) > 1:
        return D.launch(train, cfg, run_dir, make_env=make_env, overrides=overrides, choices=choices)
    run = setup_run(cfg, run_dir, D.setup(cfg), make_env, overrides, choices)
    interrupted = False
    try:
        for data in run.collector or ():
            if run.burn_in_batches:  # a resumed run's first batches: spread the episode phases, no update
                run.burn_in(data)
                continue
            run.record(run.iterate(data))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        run.stop()
    return finish(run, interrupted)


def written_artefacts(run_dir: Path) -> list[str]:
    """The files and dirs a training run wrote into ``run_dir`` (for the closing line)."""
    names = ("config.yaml", "metrics.csv", "tb", "checkpoints/last.pt", "checkpoints/best.pt", "best.json",
             "checkpoints/warm_start.pt", "demo_init.json", "training_curves.png")
    return [n for n in names if (run_dir / n).exists()]


def fold_hydra_dir_into(run_dir: Path, hydra_dir: Path, log_name: str = "train.log") -> None:
    """A resumed run writes into its own run dir: the log of Hydra's new dir is appended to that run's log, and the
    new dir (then holding only Hydra's files) removed."""
    from rockrl.config import discard_empty_run_dir

    if not run_dir.is_dir() or run_dir.resolve() == hydra_dir.resolve():
        return
    log = hydra_dir / log_name
    if log.is_file() and log.stat().st_size:
        with open(run_dir / log_name, "a") as f:
            f.write(log.read_text())
    discard_empty_run_dir(hydra_dir)


@hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")
def _hydra_main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    quiet_libraries()
    with user_errors_exit():
        try:
            train(cfg, Path(hc.runtime.output_dir), overrides=list(hc.overrides.task),
                  choices={k: v for k, v in hc.runtime.choices.items() if not k.startswith("hydra")})
        finally:
            if cfg.resume:
                fold_hydra_dir_into(resumed_run_dir(cfg.resume), Path(hc.runtime.output_dir))


def main(argv: list[str] | None = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    ranks = D.launched_ranks()
    if ranks is not None and ranks[1] > 1:  # torchrun: one Hydra app per rank
        if any(a in ("-m", "--multirun") for a in args):
            say("error: multirun (-m): not supported under torchrun; sweep with distributed=true instead")
            raise SystemExit(2)
        if ranks[0] != 0:  # rank 0 owns the run dir (train() takes its path); the others write nothing there
            args += ["hydra.run.dir=.", "hydra.output_subdir=null", "hydra/job_logging=disabled",
                     "hydra/hydra_logging=disabled"]
    run_cli(_hydra_main, args)


if __name__ == "__main__":
    main()
