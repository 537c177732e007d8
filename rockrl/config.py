"""Composing, validating and resolving the Hydra config (conf/ at the repository root).

The YAML under conf/ holds every default; the schema dataclasses below only type it (their fields are MISSING),
and code reads a fully composed config rather than inventing a fallback.

- ``compose(overrides)``: the same composition as ``python -m rockrl.train overrides...``, for tests,
  notebooks and tools; errors become one-line ``ConfigError`` s.
- ``default_config(overrides)``: ``compose`` cached: a fresh copy of what ships (an engine built without a
  config uses it); ``complete(node, group)`` merges a partial group (e.g. a sim dict) onto its composed default.
- ``upgrade_saved(saved)``: a config saved with an older checkpoint merged onto the composed defaults (the
  saved values win; the keys of retired options dropped, those of moved ones moved), so it holds every key the code
  reads.
- ``validate(cfg)``: typed schema for the groups this module owns (ppo, task, randomization, logger,
  scenario and the top-level keys) plus range checks; unknown and missing keys are rejected. Every failure
  raises ``ConfigError("<key>: <what>, got <value>")``.
- ``resolve_runtime(cfg)``: fills run-time choices in place: device (auto -> cuda:0 | cpu), and, where they
  are null, sim.num_envs and episodes from ``by_device.<cuda|cpu>`` and ppo.frames_per_batch
  (steps_per_env * num_envs, capped at total_steps).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from omegaconf import MISSING, DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from rockrl.util.tracking import tracker_names
from rockrl.util.errors import ConfigError, require

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
"""The repository's conf/ directory (requires a source checkout or an editable install)."""

CPU_TORCH_THREADS = 1  # torch intra-op threads on a CPU device (resolve_runtime)


# --- typed schema of the groups owned by the pipeline -------------------------------------------


@dataclass
class DemoInitConfig:
    enabled: bool = MISSING
    num_envs: int = MISSING
    rollouts: int = MISSING
    dagger_rounds: int = MISSING
    success_only: bool = MISSING
    epochs: int = MISSING
    batch_size: int = MISSING
    lr: float = MISSING
    log_std: float = MISSING
    critic: bool = MISSING


@dataclass
class GuidanceConfig:
    enabled: bool = MISSING
    coef: float = MISSING
    decay_steps: int = MISSING


@dataclass
class PPOConfig:
    name: str = MISSING
    hidden_sizes: list[int] = MISSING
    activation: str = MISSING
    gamma: float = MISSING
    gae_lambda: float = MISSING
    lr: float = MISSING
    lr_schedule: str = MISSING
    entropy_coef: float = MISSING
    value_coef: float = MISSING
    max_grad_norm: float = MISSING
    clip_epsilon: float = MISSING
    epochs: int = MISSING
    minibatch_size: Optional[int] = MISSING
    num_minibatches: Optional[int] = MISSING
    total_steps: int = MISSING
    steps_per_env: int = MISSING
    frames_per_batch: Optional[int] = MISSING
    normalize_advantage: bool = MISSING
    reward_scale: float = MISSING
    log_std_init: float = MISSING
    min_std: float = MISSING
    max_std: Optional[float] = MISSING
    std_mode: str = MISSING
    ortho_init: bool = MISSING
    frame_stack: int = MISSING
    policy: str = MISSING
    lstm_hidden_size: int = MISSING
    lstm_seq_len: int = MISSING
    clip_grad: str = MISSING
    desired_kl: float = MISSING
    lr_bounds: list[float] = MISSING
    clip_value: bool = MISSING
    stagger_episodes: bool = MISSING
    resume_burn_in: bool = MISSING
    bounds_loss_coef: float = MISSING
    demo_init: DemoInitConfig = field(default_factory=DemoInitConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)


@dataclass
class CurriculumConfig:
    enabled: bool = MISSING
    start_delta_prox: float = MISSING
    steps: int = MISSING


@dataclass
class ShapingConfig:
    enabled: bool = MISSING
    bucket_coef: float = MISSING
    goal_coef: float = MISSING
    gamma: Optional[float] = MISSING


@dataclass
class TaskConfig:
    name: str = MISSING
    horizon: int = MISSING
    w1: float = MISSING
    w2: float = MISSING
    w3: float = MISSING
    w4: float = MISSING
    w5: float = MISSING
    goal_reward: float = MISSING
    delta_prox: float = MISSING
    train_delta_prox: Optional[float] = MISSING
    delta_tilt: float = MISSING
    x_truncate: float = MISSING
    y_truncate: float = MISSING
    rock_thrown_speed: float = MISSING
    action_scale: list[float] = MISSING
    failure_penalty: float = MISSING
    goal_centre_reward: float = MISSING
    observation: str = MISSING
    cabin_radius: float = MISSING
    energy: str = MISSING
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    shaping: ShapingConfig = field(default_factory=ShapingConfig)


@dataclass
class ContactRandomizationConfig:
    enabled: bool = MISSING
    soil_friction: list[float] = MISSING
    soil_cohesion: list[float] = MISSING
    rock_soil_friction: list[float] = MISSING
    rock_steel_friction: list[float] = MISSING


@dataclass
class RandomizationConfig:
    name: str = MISSING
    goal_mean: list[float] = MISSING
    goal_std: float = MISSING
    goal_disc_radius: float = MISSING
    rock_density_mean: float = MISSING
    rock_density_std: float = MISSING
    rock_x_range: list[float] = MISSING
    rock_y: float = MISSING
    drop_height: float = MISSING
    geometry: str = MISSING
    random_yaw: bool = MISSING
    contact: ContactRandomizationConfig = field(default_factory=ContactRandomizationConfig)


@dataclass
class WandbConfig:
    project: str = MISSING
    entity: Optional[str] = MISSING
    offline: bool = MISSING


@dataclass
class MLflowConfig:
    tracking_uri: Optional[str] = MISSING


@dataclass
class LoggerConfig:
    name: str = MISSING
    csv: bool = MISSING
    tensorboard: bool = MISSING
    log_interval: int = MISSING
    checkpoint_interval: int = MISSING
    checkpoint_wall_s: list[int] = MISSING
    episode_window: int = MISSING
    progress_bar: bool = MISSING
    plots: bool = MISSING
    validate_interval: int = MISSING
    validate_envs: int = MISSING
    validate_episodes: int = MISSING
    validate_seed: int = MISSING
    trackers: list[str] = MISSING
    wandb: WandbConfig = MISSING
    mlflow: MLflowConfig = MISSING


@dataclass
class ScenarioConfig:
    name: str = MISSING
    mode: str = MISSING
    members: list[str] = MISSING


@dataclass
class DistributedConfig:
    enabled: bool = MISSING
    nproc: Optional[int] = MISSING
    backend: str = MISSING
    master_port: Optional[int] = MISSING


@dataclass
class DeviceSizes:
    num_envs: int = MISSING
    episodes: int = MISSING


@dataclass
class ByDeviceConfig:
    cuda: DeviceSizes = field(default_factory=DeviceSizes)
    cpu: DeviceSizes = field(default_factory=DeviceSizes)


@dataclass
class TopLevelConfig:
    seed: int = MISSING
    device: str = MISSING
    resume: Optional[str] = MISSING
    overwrite: bool = MISSING
    init_from: Optional[str] = MISSING
    checkpoint: Optional[str] = MISSING
    episodes: Optional[int] = MISSING
    baseline: bool = MISSING
    policy_action: str = MISSING
    video: bool = MISSING
    env_factory: str = MISSING
    baseline_policy: str = MISSING
    teacher_policy: Optional[str] = MISSING
    by_device: ByDeviceConfig = field(default_factory=ByDeviceConfig)


SCHEMAS = {"ppo": PPOConfig, "task": TaskConfig, "randomization": RandomizationConfig,
           "logger": LoggerConfig, "scenario": ScenarioConfig, "distributed": DistributedConfig}
SCENARIOS = ("training", "unseen_rocks", "sand", "human")  # the paper's; conf/scenario/ may hold more


def _group_names() -> set[str]:
    """Config groups present in conf/ (owned here or by other modules: sim, material, machine, ...)."""
    return {p.name for p in CONF_DIR.iterdir() if p.is_dir() and p.name != "hydra"}


def _typed(schema, node, key: str):
    """Merge ``node`` into the dataclass schema: unknown keys, missing keys and wrong types raise ConfigError
    (``key`` prefixes the names; "" for the top level)."""
    base = OmegaConf.structured(schema)
    dotted = (lambda k: f"{key}.{k}" if key else k)  # noqa: E731
    try:
        merged = OmegaConf.merge(base, node)
    except OmegaConfBaseException as exc:
        full_key = getattr(exc, "full_key", None) or ""
        bad = dotted(full_key) if full_key else (key or "config")
        msg = str(exc).splitlines()[0]
        if "not in struct" in msg or "Key '" in msg and "not" in msg:
            raise ConfigError(f"{bad}: unknown key (allowed: {', '.join(f.name for f in dataclasses.fields(schema))})") from None
        raise ConfigError(f"{bad}: {msg}") from None
    missing = sorted(OmegaConf.missing_keys(merged))
    require(not missing, dotted(missing[0]) if missing else "", "missing (conf/ holds every key; a config saved "
            "with an older checkpoint is read through rockrl.config.upgrade_saved)")
    return merged


def validate(cfg: DictConfig) -> DictConfig:
    """Check the composed config; raise ConfigError naming the first bad key. Returns ``cfg``."""
    from rockrl.task.randomization import RandomizationParams
    from rockrl.task.reward import CurriculumSchedule, RewardParams, ShapingParams

    require(isinstance(cfg, DictConfig), "config", "must be a mapping")
    allowed_top = {f.name for f in dataclasses.fields(TopLevelConfig)} | set(SCHEMAS) | _group_names()
    for key in cfg.keys():
        require(key in allowed_top, str(key), f"unknown top-level key (allowed: {', '.join(sorted(allowed_top))})")
    for key in ("sim", "ppo", "task", "randomization", "logger", "material", "machine", "rocks"):
        require(key in cfg and isinstance(cfg[key], DictConfig), key, "missing config group")
    top = {k: cfg[k] for k in (f.name for f in dataclasses.fields(TopLevelConfig)) if k in cfg}
    _typed(TopLevelConfig, OmegaConf.create(top), "")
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
    require(0.0 < p.min_std < 1.0, "ppo.min_std", "must be in (0, 1) (a floor under the std of the [-1, 1] action range)",
            p.min_std)
    if p.max_std is not None:
        require(math.isfinite(p.max_std) and p.max_std > max(math.exp(p.log_std_init), p.min_std), "ppo.max_std",
                f"must be null or above exp(ppo.log_std_init) = {math.exp(p.log_std_init):.3g} (the std a fresh policy "
                "samples with) and ppo.min_std", p.max_std)
    require(p.std_mode in STD_MODES, "ppo.std_mode", f"must be one of {', '.join(STD_MODES)}", p.std_mode)
    require(p.bounds_loss_coef >= 0 and math.isfinite(p.bounds_loss_coef), "ppo.bounds_loss_coef", "must be >= 0",
            p.bounds_loss_coef)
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
    # the reward's weights and thresholds, the training tolerance and the shaping: one rule with the env's
    RewardParams.from_cfg(t)
    CurriculumSchedule.from_cfg(t)
    ShapingParams.from_cfg(t, typed["ppo"])
    require(t.y_truncate > 0, "task.y_truncate", "must be > 0 m", t.y_truncate)
    require(t.rock_thrown_speed > 0, "task.rock_thrown_speed", "must be > 0 m/s", t.rock_thrown_speed)
    require(len(t.action_scale) == 3 and all(s > 0 for s in t.action_scale), "task.action_scale",
            "must be 3 positive speeds (boom, arm, bucket), m/s", list(t.action_scale))
    require(t.cabin_radius > 0, "task.cabin_radius", "must be > 0 m", t.cabin_radius)

    RandomizationParams.from_cfg(typed["randomization"])  # its ranges, one rule with the env's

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

    for old in MOVED_KEYS:  # e.g. +sim.contact.steel_friction=... on a command line
        parent, _, leaf = old.rpartition(".")
        node = OmegaConf.select(cfg, parent)
        if isinstance(node, DictConfig) and leaf in node:
            raise ConfigError(f"{moved_key_message(old)}, got {node[leaf]!r}")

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
    require(cfg.policy_action in POLICY_ACTIONS, "policy_action", f"must be one of {', '.join(POLICY_ACTIONS)}",
            cfg.policy_action)
    return cfg


ACTIVATIONS = {"tanh", "relu", "elu"}
POLICY_ACTIONS = ("mean", "sample")  # policy_action: how rockrl.evaluate runs the policy
POLICIES = ("mlp", "lstm")  # ppo.policy: the paper's MLP, or an LSTM before it
STD_MODES = ("global", "state")  # ppo.std_mode: a learned log-std vector, or a log-std output of the policy network
LR_SCHEDULES = ("constant", "linear", "adaptive_kl")  # ppo.lr_schedule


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
        first = (moved_key_message(m.group(1)) if m.group(1) in MOVED_KEYS
                 else f"{m.group(1)}: unknown key (to add a new key use +{m.group(1)}=...)")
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


@functools.lru_cache(maxsize=None)
def _composed_default(overrides: tuple[str, ...]) -> DictConfig:
    """The repository's conf/ composed with ``overrides``, also inside a Hydra app (whose search path, e.g. a
    --config-dir, is set aside meanwhile and restored)."""
    from hydra.core.global_hydra import GlobalHydra

    hydra = GlobalHydra.instance()
    outer = hydra.hydra if hydra.is_initialized() else None
    hydra.clear()
    try:
        cfg = compose(list(overrides), config_dir=CONF_DIR)
    finally:
        hydra.clear()
        if outer is not None:
            hydra.initialize(outer)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def default_config(overrides: list[str] | tuple[str, ...] = ()) -> DictConfig:
    """The repository's conf/ composed with ``overrides`` (cached per override list): a fresh, writable copy each
    call. What an engine (SoilDEM, World, the env) built without a config runs: the shipped defaults."""
    cfg = copy.deepcopy(_composed_default(tuple(overrides)))
    OmegaConf.set_readonly(cfg, False)
    return cfg


def complete(node, group: str) -> DictConfig:
    """``node`` (a DictConfig, a dict or None; e.g. ``{"sleep": {"enabled": False}}`` for ``group="sim"``)
    merged onto the composed default of ``group``: every key the default has, ``node``'s values winning."""
    out = default_config()
    OmegaConf.set_struct(out, False)
    if node is not None:
        out = OmegaConf.merge(out, {group: node})
    return OmegaConf.select(out, group)  # (a node of the whole config: its keys read as "<group>.<key>")


# module paths of rockrl 0.1 before its layers became subpackages, as configs saved with older checkpoints name them
LEGACY_MODULES = {"rockrl.env": "rockrl.task.env", "rockrl.scripted": "rockrl.task.scripted"}
CALLABLE_KEYS = ("env_factory", "baseline_policy", "teacher_policy")  # top-level "module:callable" values
# keys of options the engine no longer has, as configs saved with older checkpoints carry them: each selected a mode
# whose motion is the shipped engine's (the same contacts), so a saved value is dropped, not translated
RETIRED_KEYS = ("sim.neighbor.rebuild", "sim.neighbor.rebuild_interval", "sim.sleep.compact")
# keys whose option moved (old key -> new key): a value saved under the old key is moved to the new one (an old run
# loads as it ran), and the old key in a composed config (a command line's override) is an error naming the new one.
# The soil's interface frictions became the material's (conf/material/*.yaml `interface`)
MOVED_KEYS = {"sim.contact.steel_friction": "material.interface.steel_friction",
              "sim.contact.rock_soil_friction": "material.interface.rock_friction"}


def moved_key_message(old: str) -> str:
    """The one line for a key of ``MOVED_KEYS`` given where it no longer is."""
    new = MOVED_KEYS[old]
    return f"{old}: moved to {new} (the {new.split('.')[0]} preset's, conf/{new.split('.')[0]}/<name>.yaml)"


def _pop_key(node, key: str):
    """Remove the dotted ``key`` from the nested dict ``node``: (True, its value), or (False, None) where absent."""
    *path, leaf = key.split(".")
    for part in path:
        node = node.get(part) if isinstance(node, dict) else None
    if isinstance(node, dict) and leaf in node:
        return True, node.pop(leaf)
    return False, None


def upgrade_saved(saved: dict) -> dict:
    """A config saved with a checkpoint (a plain dict) merged onto the composed defaults, the saved values winning:
    the keys added since the checkpoint was written take their defaults (what the code did before they existed),
    those of retired options (``RETIRED_KEYS``) are dropped, those of moved ones (``MOVED_KEYS``) take their new
    place (where the saved config has none there), and a module path of an older layout (``LEGACY_MODULES``, e.g.
    ``rockrl.env:make_env``) names its new place."""
    base = default_config()
    OmegaConf.set_struct(base, False)
    saved = copy.deepcopy(saved)
    for key in RETIRED_KEYS:
        _pop_key(saved, key)
    for old, new in MOVED_KEYS.items():
        found, value = _pop_key(saved, old)
        if found:
            *path, leaf = new.split(".")
            node = saved
            for part in path:
                node = node.setdefault(part, {})
            node.setdefault(leaf, value)
    out = OmegaConf.to_container(OmegaConf.merge(base, OmegaConf.create(saved)), resolve=True)
    for key in CALLABLE_KEYS:
        if out.get(key):
            module_name, sep, attr = str(out[key]).partition(":")
            out[key] = LEGACY_MODULES.get(module_name, module_name) + sep + attr
    return out


# --- run-time resolution ----------------------------------------------------------------------


def resolve_runtime(cfg: DictConfig, world_size: int = 1) -> DictConfig:
    """Fill run-time choices in place (device; num_envs and episodes from by_device where null;
    frames_per_batch); returns cfg.

    On a CPU device it also limits torch to CPU_TORCH_THREADS intra-op threads: the networks are small MLPs,
    and while Warp's CPU kernels keep the main thread busy, torch's pool spin-waits (a 1024-sample Adam step of
    the 128x128 actor took 0.32 s with 2 threads, 7 ms with 1, on the 2-core CI machine under load).

    ``world_size`` (multi-GPU training): ranks that each run sim.num_envs envs; frames_per_batch stays
    per rank and is capped so that all ranks together collect about ppo.total_steps."""
    from rockrl.sim.warp_utils import resolve_device

    wanted = cfg.device if cfg.device not in (None, "", "auto") else cfg.sim.device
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
        sizes = cfg.by_device.cuda if on_cuda else cfg.by_device.cpu
        if cfg.sim.num_envs is None:
            cfg.sim.num_envs = sizes.num_envs
        if cfg.episodes is None:
            cfg.episodes = sizes.episodes
        p = cfg.ppo
        if p.frames_per_batch is None:
            n = int(cfg.sim.num_envs)
            steps = min(int(p.steps_per_env), math.ceil(int(p.total_steps) / (n * int(world_size))))
            p.frames_per_batch = steps * n
    n = int(cfg.sim.num_envs)
    require(cfg.ppo.frames_per_batch % n == 0, "ppo.frames_per_batch",
            f"must be a multiple of sim.num_envs={n}", cfg.ppo.frames_per_batch)
    return cfg


def load_callable(spec: str, key: str):
    """Import ``"module:callable"``; a missing module or attribute is a ConfigError naming ``key``."""
    import importlib

    module_name, _, attr = str(spec).partition(":")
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
           "discard_empty_run_dir", "hydra_run_dir", "default_config", "complete", "upgrade_saved",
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
    a missing ``rockrl.task.env``, and a device allocation that failed (too many envs for the GPU's memory).
    Inside a task function (``discard_run_dir``), a command that fails leaves no run dir behind that holds only
    what Hydra wrote before it started (``discard_empty_run_dir``).
    """
    from hydra.errors import HydraException

    from rockrl.util.console import say
    from rockrl.util.errors import RockRLError, is_out_of_memory, out_of_memory_message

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
    except BaseException as exc:
        _discard_current_run_dir(discard_run_dir)
        if is_out_of_memory(exc):  # a size the device cannot hold, not a bug: one line, like a bad value
            say(f"error: {out_of_memory_message(exc)}")
            raise SystemExit(2) from None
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
