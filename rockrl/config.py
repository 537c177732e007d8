"""Composing, validating and resolving the Hydra config (conf/ at the repository root).

- ``compose(overrides)``: the same composition as ``python -m rockrl.train overrides...``, for tests,
  notebooks and tools; errors become one-line ``ConfigError`` s.
- ``validate(cfg)``: typed schema for the groups this module owns (ppo, task, randomization, logger,
  scenario and the top-level keys) plus range checks; unknown keys are rejected. Every failure raises
  ``ConfigError("<key>: <what>, got <value>")``.
- ``resolve_runtime(cfg)``: fills run-time choices in place: device (auto -> cuda:0 | cpu),
  sim.num_envs (null -> 4096 on cuda, 4 on cpu), episodes (null -> 200 on cuda, 4 on cpu) and
  ppo.frames_per_batch (null -> steps_per_env * num_envs, capped at total_steps).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from rockrl.util.tracking import tracker_names
from rockrl.util.errors import ConfigError, require

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
"""The repository's conf/ directory (requires a source checkout or an editable install)."""

CPU_NUM_ENVS = 4
CUDA_NUM_ENVS = 4096
CPU_EPISODES = 4  # a quick look on a CPU (~1 min per scenario at default fidelity); pass episodes=N
CPU_TORCH_THREADS = 1  # torch intra-op threads on a CPU device (resolve_runtime)
CUDA_EPISODES = 200  # the full table (>= 200 episodes per scenario)


# --- typed schema of the groups owned by the pipeline -------------------------------------------


@dataclass
class DemoInitConfig:
    enabled: bool = False
    num_envs: int = 256
    rollouts: int = 1
    dagger_rounds: int = 0
    success_only: bool = True
    epochs: int = 30
    batch_size: int = 4096
    lr: float = 1e-3
    log_std: float = -1.0
    critic: bool = True


@dataclass
class GuidanceConfig:
    enabled: bool = False
    coef: float = 1.0
    decay_steps: int = 0


@dataclass
class PPOConfig:
    name: str = "paper"
    hidden_sizes: list[int] = field(default_factory=lambda: [128, 128])
    activation: str = "tanh"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    lr: float = 3e-4
    lr_schedule: str = "constant"
    entropy_coef: float = 3e-4
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    clip_epsilon: float = 0.2
    epochs: int = 4
    minibatch_size: Optional[int] = 128
    num_minibatches: Optional[int] = None
    total_steps: int = 15_000_000
    steps_per_env: int = 2048
    frames_per_batch: Optional[int] = None
    normalize_advantage: bool = True
    reward_scale: float = 1.0
    log_std_init: float = 0.0
    ortho_init: bool = True
    frame_stack: int = 1
    policy: str = "mlp"
    lstm_hidden_size: int = 256
    lstm_seq_len: int = 32
    clip_grad: str = "joint"
    desired_kl: float = 0.01
    lr_bounds: list[float] = field(default_factory=lambda: [1e-5, 1e-2])
    clip_value: bool = False
    stagger_episodes: bool = False
    resume_burn_in: bool = False
    demo_init: DemoInitConfig = field(default_factory=DemoInitConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)


@dataclass
class CurriculumConfig:
    enabled: bool = False
    start_delta_prox: float = 0.6
    steps: int = 5_000_000


@dataclass
class ShapingConfig:
    enabled: bool = False
    bucket_coef: float = 1.0
    goal_coef: float = 0.0
    gamma: Optional[float] = None


@dataclass
class TaskConfig:
    name: str = "paper"
    horizon: int = 500
    w1: float = 13.0
    w2: float = 8.0
    w3: float = 120000.0
    w4: float = 12.0
    w5: float = 1.0
    goal_reward: float = 5.0
    delta_prox: float = 0.2
    delta_tilt: float = 0.1
    x_truncate: float = -13.0
    y_truncate: float = 1.0
    rock_thrown_speed: float = 4.0
    action_scale: list[float] = field(default_factory=lambda: [0.3, 0.3, 0.2])
    failure_penalty: float = 0.0
    observation: str = "paper"
    cabin_radius: float = 4.0
    energy: str = "literal"
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    shaping: ShapingConfig = field(default_factory=ShapingConfig)


@dataclass
class ContactRandomizationConfig:
    enabled: bool = False
    soil_friction: list[float] = field(default_factory=lambda: [0.8, 1.2])
    soil_cohesion: list[float] = field(default_factory=lambda: [0.5, 1.5])
    rock_soil_friction: list[float] = field(default_factory=lambda: [0.8, 1.2])
    rock_steel_friction: list[float] = field(default_factory=lambda: [0.8, 1.2])


@dataclass
class RandomizationConfig:
    name: str = "paper"
    goal_mean: list[float] = field(default_factory=lambda: [-7.0, 1.5])
    goal_std: float = 0.1
    goal_disc_radius: float = 0.3
    rock_density_mean: float = 2000.0
    rock_density_std: float = 85.0
    rock_x_range: list[float] = field(default_factory=lambda: [-11.5, -8.0])
    rock_y: float = 0.0
    drop_height: float = 0.5
    geometry: str = "uniform"
    contact: ContactRandomizationConfig = field(default_factory=ContactRandomizationConfig)


@dataclass
class WandbConfig:
    project: str = "rockrl"
    entity: Optional[str] = None
    offline: bool = False


@dataclass
class MLflowConfig:
    tracking_uri: Optional[str] = None


@dataclass
class LoggerConfig:
    name: str = "default"
    csv: bool = True
    tensorboard: bool = True
    log_interval: int = 1
    checkpoint_interval: int = 10
    checkpoint_wall_s: list[int] = field(default_factory=list)
    episode_window: int = 100
    progress_bar: bool = True
    plots: bool = True
    validate_interval: int = 0
    validate_envs: int = 16
    validate_episodes: int = 16
    validate_seed: int = 1_000_000
    trackers: list[str] = field(default_factory=list)
    wandb: WandbConfig = field(default_factory=WandbConfig)
    mlflow: MLflowConfig = field(default_factory=MLflowConfig)


@dataclass
class ScenarioConfig:
    name: str = "training"
    mode: str = "policy"
    members: list[str] = field(default_factory=list)


@dataclass
class DistributedConfig:
    enabled: bool = False
    nproc: Optional[int] = None
    backend: str = "auto"
    master_port: Optional[int] = None


@dataclass
class TopLevelConfig:
    seed: int = 0
    device: str = "auto"
    resume: Optional[str] = None
    overwrite: bool = False
    init_from: Optional[str] = None
    checkpoint: Optional[str] = None
    episodes: Optional[int] = None
    baseline: bool = False
    video: bool = False
    env_factory: str = "rockrl.task.env:make_env"
    baseline_policy: str = "rockrl.task.scripted:EarlyCurlCapturePolicy"
    teacher_policy: Optional[str] = "rockrl.task.scripted:MemorylessCapturePolicy"


SCHEMAS = {"ppo": PPOConfig, "task": TaskConfig, "randomization": RandomizationConfig,
           "logger": LoggerConfig, "scenario": ScenarioConfig, "distributed": DistributedConfig}
SCENARIOS = ("training", "unseen_rocks", "sand", "human")  # the paper's; conf/scenario/ may hold more


def _group_names() -> set[str]:
    """Config groups present in conf/ (owned here or by other modules: sim, material, machine, ...)."""
    return {p.name for p in CONF_DIR.iterdir() if p.is_dir() and p.name != "hydra"}


def _typed(schema, node, key: str):
    """Merge ``node`` into the dataclass schema: unknown keys and wrong types raise ConfigError."""
    base = OmegaConf.structured(schema)
    try:
        merged = OmegaConf.merge(base, node)
    except OmegaConfBaseException as exc:
        full_key = getattr(exc, "full_key", None) or ""
        bad = f"{key}.{full_key}" if full_key else key
        msg = str(exc).splitlines()[0]
        if "not in struct" in msg or "Key '" in msg and "not" in msg:
            raise ConfigError(f"{bad}: unknown key (allowed: {', '.join(f.name for f in dataclasses.fields(schema))})") from None
        raise ConfigError(f"{bad}: {msg}") from None
    return merged


def validate(cfg: DictConfig) -> DictConfig:
    """Check the composed config; raise ConfigError naming the first bad key. Returns ``cfg``."""
    require(isinstance(cfg, DictConfig), "config", "must be a mapping")
    allowed_top = {f.name for f in dataclasses.fields(TopLevelConfig)} | set(SCHEMAS) | _group_names()
    for key in cfg.keys():
        require(key in allowed_top, str(key), f"unknown top-level key (allowed: {', '.join(sorted(allowed_top))})")
    for key in ("sim", "ppo", "task", "randomization", "logger", "material", "machine", "rocks"):
        require(key in cfg and isinstance(cfg[key], DictConfig), key, "missing config group")
    top = {k: cfg[k] for k in (f.name for f in dataclasses.fields(TopLevelConfig)) if k in cfg}
    _typed(TopLevelConfig, OmegaConf.create(top), "config")
    typed = {name: _typed(schema, cfg[name], name) for name, schema in SCHEMAS.items() if name in cfg}

    p = typed["ppo"]
    require(len(p.hidden_sizes) >= 1 and all(h >= 1 for h in p.hidden_sizes), "ppo.hidden_sizes",
            "must be a non-empty list of positive widths", list(p.hidden_sizes))
    require(p.activation in ACTIVATIONS, "ppo.activation", f"must be one of {sorted(ACTIVATIONS)}", p.activation)
    require(0.0 < p.gamma <= 1.0, "ppo.gamma", "must be in (0, 1]", p.gamma)
    require(0.0 <= p.gae_lambda <= 1.0, "ppo.gae_lambda", "must be in [0, 1]", p.gae_lambda)
    require(p.lr > 0 and math.isfinite(p.lr), "ppo.lr", "must be > 0", p.lr)
    require(p.lr_schedule in LR_SCHEDULES, "ppo.lr_schedule", f"must be one of {', '.join(LR_SCHEDULES)}", p.lr_schedule)
    require(p.clip_grad in ("joint", "separate"), "ppo.clip_grad", "must be joint or separate", p.clip_grad)
    require(len(p.lr_bounds) == 2 and 0.0 < p.lr_bounds[0] <= p.lr_bounds[1], "ppo.lr_bounds",
            "must be [low, high] with 0 < low <= high (the adaptive_kl learning rate's range)", list(p.lr_bounds))
    require(0.0 < p.desired_kl < math.inf, "ppo.desired_kl", "must be > 0 (the KL target of lr_schedule=adaptive_kl)",
            p.desired_kl)
    require(p.entropy_coef >= 0, "ppo.entropy_coef", "must be >= 0", p.entropy_coef)
    require(p.value_coef > 0, "ppo.value_coef", "must be > 0", p.value_coef)
    require(p.max_grad_norm > 0, "ppo.max_grad_norm", "must be > 0", p.max_grad_norm)
    require(0.0 < p.clip_epsilon < 1.0, "ppo.clip_epsilon", "must be in (0, 1)", p.clip_epsilon)
    require(p.epochs >= 1, "ppo.epochs", "must be >= 1", p.epochs)
    require((p.minibatch_size is None) != (p.num_minibatches is None), "ppo.minibatch_size",
            "set exactly one of ppo.minibatch_size and ppo.num_minibatches",
            (p.minibatch_size, p.num_minibatches))
    require(p.minibatch_size is None or p.minibatch_size >= 1, "ppo.minibatch_size", "must be >= 1", p.minibatch_size)
    require(p.num_minibatches is None or p.num_minibatches >= 1, "ppo.num_minibatches", "must be >= 1", p.num_minibatches)
    require(p.total_steps >= 1, "ppo.total_steps", "must be >= 1", p.total_steps)
    require(p.steps_per_env >= 1, "ppo.steps_per_env", "must be >= 1", p.steps_per_env)
    require(p.frames_per_batch is None or p.frames_per_batch >= 1, "ppo.frames_per_batch", "must be >= 1", p.frames_per_batch)
    require(p.reward_scale > 0, "ppo.reward_scale", "must be > 0", p.reward_scale)
    require(p.frame_stack >= 1, "ppo.frame_stack", "must be >= 1 (1 = the paper's single observation)", p.frame_stack)
    require(p.policy in POLICIES, "ppo.policy", f"must be one of {', '.join(POLICIES)}", p.policy)
    require(p.lstm_hidden_size >= 1, "ppo.lstm_hidden_size", "must be >= 1", p.lstm_hidden_size)
    require(p.lstm_seq_len >= 1, "ppo.lstm_seq_len", "must be >= 1", p.lstm_seq_len)
    d = p.demo_init
    for key in ("num_envs", "rollouts", "epochs", "batch_size"):
        require(getattr(d, key) >= 1, f"ppo.demo_init.{key}", "must be >= 1", getattr(d, key))
    require(d.dagger_rounds >= 0, "ppo.demo_init.dagger_rounds", "must be >= 0", d.dagger_rounds)
    require(d.lr > 0 and math.isfinite(d.lr), "ppo.demo_init.lr", "must be > 0", d.lr)
    require(math.isfinite(d.log_std), "ppo.demo_init.log_std", "must be a finite number", d.log_std)
    g = p.guidance
    require(g.coef >= 0 and math.isfinite(g.coef), "ppo.guidance.coef", "must be >= 0", g.coef)
    require(g.decay_steps >= 0, "ppo.guidance.decay_steps", "must be >= 0 (0 = constant)", g.decay_steps)
    require(not (g.enabled and p.policy != "mlp"), "ppo.guidance.enabled",
            "needs the MLP policy (ppo.policy=mlp): the controller's labels are per step", p.policy)

    t = typed["task"]
    require(t.horizon >= 1, "task.horizon", "must be >= 1", t.horizon)
    for w in ("w1", "w2", "w3", "w4", "w5"):
        require(getattr(t, w) > 0, f"task.{w}", "must be > 0 (it divides a penalty)", getattr(t, w))
    require(t.delta_prox > 0, "task.delta_prox", "must be > 0 m", t.delta_prox)
    require(t.delta_tilt > 0, "task.delta_tilt", "must be > 0 rad", t.delta_tilt)
    require(t.y_truncate > 0, "task.y_truncate", "must be > 0 m", t.y_truncate)
    require(t.rock_thrown_speed > 0, "task.rock_thrown_speed", "must be > 0 m/s", t.rock_thrown_speed)
    require(len(t.action_scale) == 3 and all(s > 0 for s in t.action_scale), "task.action_scale",
            "must be 3 positive speeds (boom, arm, bucket), m/s", list(t.action_scale))
    require(t.failure_penalty >= 0, "task.failure_penalty", "must be >= 0 (a magnitude; it is subtracted)", t.failure_penalty)
    require(t.cabin_radius > 0, "task.cabin_radius", "must be > 0 m", t.cabin_radius)
    require(t.curriculum.start_delta_prox >= t.delta_prox, "task.curriculum.start_delta_prox",
            f"must be >= task.delta_prox={t.delta_prox} m (it shrinks)", t.curriculum.start_delta_prox)
    require(t.curriculum.steps >= 1, "task.curriculum.steps", "must be >= 1 (env steps)", t.curriculum.steps)
    require(t.energy in ("literal", "power"), "task.energy", "must be literal (the paper's formula, a normalised) or "
            "power (a in m/s)", t.energy)
    sh = t.shaping
    for k in ("bucket_coef", "goal_coef"):
        require(getattr(sh, k) >= 0 and math.isfinite(getattr(sh, k)), f"task.shaping.{k}", "must be >= 0",
                getattr(sh, k))
    require(sh.gamma is None or 0.0 < sh.gamma <= 1.0, "task.shaping.gamma", "must be in (0, 1] (null = ppo.gamma)",
            sh.gamma)

    r = typed["randomization"]
    require(len(r.goal_mean) == 2, "randomization.goal_mean", "must be (x, z)", list(r.goal_mean))
    require(r.goal_std >= 0, "randomization.goal_std", "must be >= 0", r.goal_std)
    require(r.goal_disc_radius >= 0, "randomization.goal_disc_radius", "must be >= 0", r.goal_disc_radius)
    require(r.rock_density_mean > 0, "randomization.rock_density_mean", "must be > 0", r.rock_density_mean)
    require(r.rock_density_std >= 0, "randomization.rock_density_std", "must be >= 0", r.rock_density_std)
    require(len(r.rock_x_range) == 2 and r.rock_x_range[0] <= r.rock_x_range[1], "randomization.rock_x_range",
            "must be [low, high] with low <= high", list(r.rock_x_range))
    require(r.drop_height >= 0, "randomization.drop_height", "must be >= 0 m", r.drop_height)
    require(r.geometry == "uniform", "randomization.geometry", "must be uniform", r.geometry)
    from rockrl.task.randomization import ContactRandomization

    ContactRandomization.from_cfg(r.contact)  # ranges of the contact multipliers: [low, high], 0 <= low <= high

    if "distributed" in typed:
        d = typed["distributed"]
        require(d.nproc is None or d.nproc >= 1, "distributed.nproc", "must be >= 1 (or null = all visible GPUs)", d.nproc)
        require(d.backend in ("auto", "nccl", "gloo"), "distributed.backend", "must be auto, nccl or gloo", d.backend)
        require(d.master_port is None or 1 <= d.master_port <= 65535, "distributed.master_port",
                "must be a TCP port (or null = a free one)", d.master_port)

    lg = typed["logger"]
    for k in ("log_interval", "checkpoint_interval", "episode_window", "validate_envs", "validate_episodes"):
        require(getattr(lg, k) >= 1, f"logger.{k}", "must be >= 1", getattr(lg, k))
    for mark in lg.checkpoint_wall_s:
        require(isinstance(mark, int) and not isinstance(mark, bool) and mark >= 1, "logger.checkpoint_wall_s",
                "must be a list of whole seconds >= 1", list(lg.checkpoint_wall_s))
    require(lg.validate_interval >= 0, "logger.validate_interval", "must be >= 0 (0 = no validation)",
            lg.validate_interval)
    require(lg.validate_episodes % lg.validate_envs == 0, "logger.validate_episodes",
            f"must be a multiple of logger.validate_envs={lg.validate_envs} (whole batches of episodes)",
            lg.validate_episodes)
    tracker_names(cfg.logger)  # W&B / MLflow: known, installed, MLflow's store named

    if "scenario" in typed:
        s = typed["scenario"]
        # open: a scenario is any file of the scenario group (conf/scenario/ or a hydra.searchpath entry); its name
        # labels the results, and each member of a list (scenario=all) is composed as +scenario=<member>
        require(re.fullmatch(r"[A-Za-z0-9_.-]+", str(s.name)) is not None, "scenario.name",
                "must be a name of letters, digits, '_', '-' or '.'", s.name)
        require(s.mode in ("policy", "human"), "scenario.mode", "must be policy or human", s.mode)
        for m in s.members:
            require(re.fullmatch(r"[A-Za-z0-9_.-]+", str(m)) is not None and m != "all", "scenario.members",
                    "entries must be scenario names (not 'all')", m)

    sim = cfg.sim
    n = sim.get("num_envs", None)
    require(n is None or (isinstance(n, int) and not isinstance(n, bool) and n >= 1), "sim.num_envs",
            "must be an integer >= 1 (or null = auto)", n)
    require(isinstance(cfg.seed, int), "seed", "must be an integer", cfg.seed)
    for key in ("env_factory", "baseline_policy"):
        require(re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*", str(cfg.get(key, ""))) is not None, key,
                'must be "module:callable"', cfg.get(key))
    ep = cfg.get("episodes", None)
    require(ep is None or ep >= 1, "episodes", "must be >= 1 (or null = auto)", ep)
    return cfg


ACTIVATIONS = {"tanh", "relu", "elu"}
POLICIES = ("mlp", "lstm")
LR_SCHEDULES = ("constant", "linear", "adaptive_kl")  # ppo.lr_schedule  # ppo.policy: the paper's MLP, or an LSTM before it


# --- composition ------------------------------------------------------------------------------


def _one_line_hydra_error(exc: Exception) -> str:
    """Hydra's composition errors are multi-line; keep the cause and the available options."""
    text = str(exc).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    first = lines[0] if lines else type(exc).__name__
    first = re.sub(r"^In '[^']*': ", "", first)
    options = []
    if "Available options" in text:
        block = text.split("Available options", 1)[1].splitlines()[1:]
        for ln in block:
            if not ln.startswith(("\t", "  ")) or not ln.strip():
                break
            options.append(ln.strip())
    if options:
        first += f" (available: {', '.join(options)})"
    if first.startswith("Error parsing override"):
        first += " (arguments are key=value Hydra overrides)"
    m = re.match(r"^Ambiguous value for argument '([^'=]+)=", first)
    if m:  # a comma-separated value outside --multirun
        first = (f"{m.group(1)}: {first} (a list is {m.group(1)}=[a,b], quoted in the shell: '{m.group(1)}=[a,b]'; "
                 "a sweep needs --multirun)")
    cause = str(getattr(exc, "__cause__", None) or "")
    m = re.match(r"^Could not override '([^']+)'", first)
    if m and "not in struct" in cause:
        first = f"{m.group(1)}: unknown key (to add a new key use +{m.group(1)}=...)"
    return first


def normalise_overrides(overrides: list[str]) -> list[str]:
    """Accept ``scenario=x`` as well as ``+scenario=x`` (scenarios are appended overlays), and
    ``distributed=true|false`` for ``distributed.enabled=...`` (the block also holds nproc, backend)."""
    out = []
    for o in overrides:
        if re.match(r"^scenario=", o):
            o = "+" + o
        elif m := re.match(r"^distributed=(true|false)$", o, re.IGNORECASE):
            o = f"distributed.enabled={m.group(1).lower()}"
        out.append(o)
    return out


def compose(overrides: list[str] | None = None, config_dir: str | os.PathLike | None = None,
            config_name: str = "config", check: bool = True) -> DictConfig:
    """Compose conf/<config_name>.yaml with Hydra overrides (as on the command line) and validate it.

    ``config_dir`` replaces the repo conf/ (tests). Raises ConfigError with one line on any
    composition error (unknown group option, unknown key, bad override syntax).
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    overrides = normalise_overrides(list(overrides or []))
    directory = str(Path(config_dir or CONF_DIR).resolve())
    was_initialised = GlobalHydra.instance().is_initialized()
    try:
        if was_initialised:  # inside a Hydra app: reuse its search path
            cfg = hydra_compose(config_name=config_name, overrides=overrides)
        else:
            with initialize_config_dir(config_dir=directory, version_base="1.3"):
                cfg = hydra_compose(config_name=config_name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(_one_line_hydra_error(exc)) from None
    if check:
        validate(cfg)
    return cfg


# --- run-time resolution ----------------------------------------------------------------------


def resolve_runtime(cfg: DictConfig, world_size: int = 1) -> DictConfig:
    """Fill run-time choices in place (device, num_envs, episodes, frames_per_batch); returns cfg.

    On a CPU device it also limits torch to CPU_TORCH_THREADS intra-op threads: the networks are small MLPs,
    and while Warp's CPU kernels keep the main thread busy, torch's pool spin-waits (a 1024-sample Adam step of
    the 128x128 actor took 0.32 s with 2 threads, 7 ms with 1, on the 2-core CI machine under load).

    ``world_size`` (multi-GPU training): ranks that each run sim.num_envs envs; frames_per_batch stays
    per rank and is capped so that all ranks together collect about ppo.total_steps."""
    from rockrl.sim.warp_utils import resolve_device

    wanted = cfg.device if cfg.device not in (None, "", "auto") else cfg.sim.get("device", "auto")
    try:
        device = resolve_device(wanted)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("sim.device", "device", 1)) from None
    on_cuda = device.startswith("cuda")
    if not on_cuda:
        import torch

        torch.set_num_threads(min(torch.get_num_threads(), CPU_TORCH_THREADS))
    with open_dict(cfg):
        cfg.device = device
        cfg.sim.device = device
        if cfg.sim.get("num_envs", None) is None:
            cfg.sim.num_envs = CUDA_NUM_ENVS if on_cuda else CPU_NUM_ENVS
        if cfg.get("episodes", None) is None:
            cfg.episodes = CUDA_EPISODES if on_cuda else CPU_EPISODES
        p = cfg.ppo
        if p.frames_per_batch is None:
            n = int(cfg.sim.num_envs)
            steps = min(int(p.steps_per_env), math.ceil(int(p.total_steps) / (n * int(world_size))))
            p.frames_per_batch = steps * n
    n = int(cfg.sim.num_envs)
    require(cfg.ppo.frames_per_batch % n == 0, "ppo.frames_per_batch",
            f"must be a multiple of sim.num_envs={n}", cfg.ppo.frames_per_batch)
    return cfg


# module paths of rockrl 0.1 before its layers became subpackages, as configs saved with older checkpoints name them
LEGACY_MODULES = {"rockrl.task.env": "rockrl.task.env", "rockrl.task.scripted": "rockrl.task.scripted"}


def load_callable(spec: str, key: str):
    """Import ``"module:callable"``; a missing module or attribute is a ConfigError naming ``key``. A module path of
    an older layout (``LEGACY_MODULES``, e.g. ``rockrl.task.env:make_env`` in a saved config) loads from its new place."""
    import importlib

    module_name, _, attr = str(spec).partition(":")
    module_name = LEGACY_MODULES.get(module_name, module_name)
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            hint = " (RockCaptureEnv has not landed in this checkout)" if module_name == "rockrl.task.env" else ""
            raise ConfigError(f"{key}: module {module_name!r} not found{hint}, got {spec!r}") from None
        raise
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ConfigError(f"{key}: {module_name} has no {attr!r}, got {spec!r}") from None


def minibatch_size(ppo: DictConfig) -> int:
    """Samples per minibatch from ppo.minibatch_size (capped at the rollout size, for tiny runs) or
    from ppo.num_minibatches (rollout size // count)."""
    fpb = ppo.frames_per_batch
    require(fpb is not None, "ppo.frames_per_batch", "unresolved; call resolve_runtime first")
    if ppo.get("minibatch_size", None) is not None:
        return min(int(ppo.minibatch_size), int(fpb))
    return max(1, int(fpb) // int(ppo.num_minibatches))


def to_container(cfg: DictConfig) -> dict:
    """Plain resolved dict (for checkpoints and config.yaml in the run dir)."""
    return OmegaConf.to_container(cfg, resolve=True)


def from_container(data: dict) -> DictConfig:
    return OmegaConf.create(data)


__all__ = ["CONF_DIR", "compose", "validate", "resolve_runtime", "minibatch_size", "normalise_overrides", "run_cli", "cli_status", "user_errors_exit", "load_callable",
           "discard_empty_run_dir", "hydra_run_dir",
           "to_container", "from_container", "PPOConfig", "TaskConfig", "RandomizationConfig",
           "LoggerConfig", "ScenarioConfig"]


# --- command-line entry points ------------------------------------------------------------------


def tool_app(config_name: str, run):
    """The ``@hydra.main`` of a tool with a primary config of its own (conf/<config_name>.yaml): calls
    ``run(cfg, hydra_config)`` (Hydra's runtime config: the task overrides, group choices, output dir) under the
    tools' one-line user errors. Run it with ``run_cli`` or ``cli_status``."""
    import hydra

    @hydra.main(config_path=str(CONF_DIR), config_name=config_name, version_base="1.3")
    def _main(cfg) -> None:
        from hydra.core.hydra_config import HydraConfig

        with user_errors_exit():
            run(cfg, HydraConfig.get())

    return _main


def run_cli(hydra_app, argv: list[str] | None = None) -> None:
    """Run a ``@hydra.main`` app with rockrl's error contract: user errors (bad overrides, unknown
    group options, ConfigError/AssetError/CheckpointError) print one line ``error: ...`` and exit 2.

    ``scenario=x`` is accepted for ``+scenario=x``. Other exceptions keep their traceback (bugs).
    """
    import sys

    args = normalise_overrides(list(sys.argv[1:] if argv is None else argv))
    saved_argv, saved_env = sys.argv, os.environ.get("HYDRA_FULL_ERROR")
    sys.argv = [saved_argv[0] if saved_argv else "rockrl"] + args
    os.environ["HYDRA_FULL_ERROR"] = "1"  # let Hydra raise instead of printing its multi-line report
    try:
        with user_errors_exit(discard_run_dir=False):  # (the task functions' own user_errors_exit() discards)
            hydra_app()
    finally:
        sys.argv = saved_argv
        if saved_env is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = saved_env


def cli_status(hydra_app, argv: list[str] | None = None) -> int:
    """:func:`run_cli`, returning the exit status instead of raising SystemExit (0; 2 after a one-line
    ``error: ...``): for the tools whose ``main()`` returns it (bench, export, replay)."""
    try:
        run_cli(hydra_app, argv)
    except SystemExit as exc:
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    return 0


@contextlib.contextmanager
def user_errors_exit(discard_run_dir: bool = True):
    """Turn user errors into one line ``error: ...`` on stderr and exit status 2 (no traceback).

    Used around Hydra apps and inside their task functions (Hydra would otherwise add its own
    "Error executing job" line): RockRLError, Hydra composition/override errors, OmegaConf errors,
    and a missing ``rockrl.task.env``. Inside a task function (``discard_run_dir``), a command that fails
    leaves no run dir behind that holds only what Hydra wrote before it started (``discard_empty_run_dir``).
    """
    from hydra.errors import HydraException

    from rockrl.util.console import say
    from rockrl.util.errors import RockRLError

    try:
        yield
    except RockRLError as exc:
        say(f"error: {exc}")
        _discard_current_run_dir(discard_run_dir)
        raise SystemExit(2) from None
    except (HydraException, OmegaConfBaseException) as exc:
        say(f"error: {_one_line_hydra_error(exc)}")
        _discard_current_run_dir(discard_run_dir)
        raise SystemExit(2) from None
    except BaseException:
        _discard_current_run_dir(discard_run_dir)
        raise


HYDRA_RUN_FILES = {"config.yaml", "hydra.yaml", "overrides.yaml"}  # what Hydra writes under <run dir>/.hydra/


def discard_empty_run_dir(run_dir: str | os.PathLike) -> bool:
    """Remove ``run_dir`` if it holds nothing but what Hydra writes before a tool starts (``.hydra/`` with its
    three files, ``*.log``), and its date folder (Hydra's ``outputs/<date>/``) if that is then empty. A dir with
    anything else in it, a dir without ``.hydra/`` and the working dir are kept untouched. Returns whether it
    removed it."""
    import shutil

    d = Path(run_dir)
    if not d.is_dir() or not (d / ".hydra").is_dir() or d.resolve() == Path.cwd().resolve():
        return False  # not a dir Hydra wrote its files into (e.g. hydra.output_subdir=null), or the working dir
    entries = list(d.iterdir())
    logs = [e for e in entries if e.name.endswith(".log") and e.is_file()]
    hydra_dir = d / ".hydra"
    if any(e not in logs and e != hydra_dir for e in entries):
        return False
    if hydra_dir.exists() and not (hydra_dir.is_dir() and
                                   all(f.is_file() and f.name in HYDRA_RUN_FILES for f in hydra_dir.iterdir())):
        return False
    shutil.rmtree(hydra_dir, ignore_errors=True)
    for log in logs:
        log.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        d.rmdir()
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}", d.parent.name) and not any(d.parent.iterdir()):
            d.parent.rmdir()
            if d.parent.parent.name == "outputs" and not any(d.parent.parent.iterdir()):
                d.parent.parent.rmdir()
    return not d.exists()


def hydra_run_dir() -> Path | None:
    """The output dir of the Hydra job running now (None outside one)."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return None
    out = OmegaConf.select(HydraConfig.get(), "runtime.output_dir")
    return Path(out) if out else None


def _discard_current_run_dir(enabled: bool) -> None:
    if enabled and (d := hydra_run_dir()) is not None:
        discard_empty_run_dir(d)
