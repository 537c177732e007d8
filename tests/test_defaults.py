"""One source for every default: the composed conf/ (rockrl.config.default_config).

- An engine built without a config runs what ships (SoilDEM, the contact and clump settings).
- Every config key the code reads while it builds an env, trains, resumes and evaluates at sim=ci is in the composed
  default config (the accesses are recorded on omegaconf's DictConfig); the check fails for a key deleted from conf/.
- The shipped policy's saved config, which predates several options, is upgraded on load and still resumes,
  fine-tunes and evaluates.
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path

import pytest
import yaml
from omegaconf import DictConfig, OmegaConf

import rockrl.config as C
from rockrl import evaluate as E
from rockrl import train as T
from rockrl.config import compose, default_config, resolve_runtime, upgrade_saved
from rockrl.sim.dem import SoilDEM
from rockrl.sim.materials import SoilMaterial, load_material_cfg
from rockrl.util.checkpoint import load_checkpoint, save_checkpoint

BOX = dict(x_min=-0.5, x_max=0.5, y_half_width=0.5, depth=1.0, surface_z=0.0)
SHORT = ["sim=ci", "device=cpu", "task.horizon=6", "ppo.steps_per_env=6", "logger.progress_bar=false",
         "logger.plots=false", "logger.tensorboard=false"]


def test_soil_built_without_a_config_runs_the_shipped_engine():
    sim = default_config().sim
    mat = SoilMaterial.for_sim(load_material_cfg("dirt"), None)
    assert (mat.particle_radius, mat.dt_fraction) == (sim.particle.radius, sim.dt_fraction)
    dem = SoilDEM(1, 4, mat, BOX)
    assert dem.check_interval == sim.neighbor.check_interval
    assert dem.reset_distance == pytest.approx(sim.neighbor.reset_share * dem.rebuild_trigger)
    assert dem.sleep_after == sim.sleep.after and dem.awake_list == 1
    assert dem.skin == pytest.approx(sim.neighbor.skin * mat.particle_radius)
    # a part of the sim group names what differs; the rest is still what ships
    ref = SoilDEM(1, 4, mat, BOX, {"neighbor": {"skin": 1.0}})
    assert ref.skin == pytest.approx(mat.particle_radius) and ref.sleep_after == sim.sleep.after


def test_the_default_config_is_a_fresh_copy_of_conf():
    a = default_config()
    a.sim.neighbor.max_speed = -1.0
    assert default_config().sim.neighbor.max_speed == compose([]).sim.neighbor.max_speed
    assert default_config(["sim=ci"]).sim.num_envs == compose(["sim=ci"]).sim.num_envs


def test_evaluation_episodes_and_env_counts_come_from_by_device():
    cfg = resolve_runtime(compose(["device=cpu"]))
    assert (cfg.episodes, cfg.sim.num_envs) == (cfg.by_device.cpu.episodes, cfg.by_device.cpu.num_envs)
    cfg = resolve_runtime(compose(["device=cpu", "by_device.cpu.episodes=7", "episodes=null"]))
    assert cfg.episodes == 7


def test_random_yaw_is_set_from_the_command_line():
    assert compose([]).randomization.random_yaw is False
    assert compose(["randomization.random_yaw=true"]).randomization.random_yaw is True


@pytest.mark.parametrize("override, key", [("randomization.rock_x_range=[-8.0,-11.5]", "randomization.rock_x_range"),
                                           ("realism.actuation.delay_steps=[3,1]", "realism.actuation.delay_steps"),
                                           ("randomization.contact.soil_friction=[-0.1,1.0]",
                                            "randomization.contact.soil_friction")])
def test_every_range_follows_one_rule(override, key):
    """[low, high] with low <= high everywhere (rockrl.util.errors.require_range): a fixed value is a range too."""
    from rockrl.task.realism import RealismParams
    from rockrl.util.errors import ConfigError

    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + r": must be \[low, high\] with"):
        RealismParams.from_cfg(compose([override]).realism)  # validate reads the randomization's, the env the realism's
    assert compose(["randomization.rock_x_range=[-9.0,-9.0]"]).randomization.rock_x_range == [-9.0, -9.0]


# --- every key the code reads is in the composed default ---------------------------------------------------------


@contextlib.contextmanager
def recorded_reads():
    """Record the full key of every read (attribute, item, ``get``) on a run config (a root holding ``ppo``)."""
    seen: set[str] = set()
    originals = {name: getattr(DictConfig, name) for name in ("__getattr__", "__getitem__", "get")}

    def wrap(name):
        inner = originals[name]

        def read(self, key, *args, **kwargs):
            if isinstance(key, str) and not key.startswith("_"):
                root = self._get_root()
                if isinstance(root, DictConfig) and "ppo" in root and "sim" in root:
                    seen.add(self._get_full_key(key))
            return inner(self, key, *args, **kwargs)

        return read

    for name in originals:
        setattr(DictConfig, name, wrap(name))
    try:
        yield seen
    finally:
        for name, fn in originals.items():
            setattr(DictConfig, name, fn)


def keys_not_in(default: DictConfig, keys) -> list[str]:
    sentinel = object()
    return sorted(k for k in keys if not k.startswith("hydra") and k != "defaults"  # Hydra's own reads
                  and OmegaConf.select(default, k, default=sentinel, throw_on_missing=False) is sentinel)


def run_pipeline(tmp_path: Path, conf_dir: Path | None = None) -> None:
    """Build an env and step it, train two short iterations (with validation), resume, fine-tune and evaluate."""
    from rockrl.config import load_callable

    extra = [] if conf_dir is None else ["--config-dir", str(conf_dir)]
    cfg = resolve_runtime(compose(SHORT, conf_dir))
    env = load_callable(cfg.env_factory, "env_factory")(cfg)
    env.rollout(3)
    run = tmp_path / "run"
    T.main([*extra, *SHORT, "ppo.total_steps=24", "logger.validate_interval=1", "logger.validate_envs=2",
            "logger.validate_episodes=2", f"hydra.run.dir={run}"])
    T.main([*extra, *SHORT, f"resume={run}", "ppo.total_steps=36", f"hydra.run.dir={tmp_path / 'resumed'}"])
    T.main([*extra, *SHORT, f"init_from={run}", "ppo.total_steps=12", f"hydra.run.dir={tmp_path / 'tuned'}"])
    E.main([*extra, f"checkpoint={run / 'checkpoints' / 'last.pt'}", *SHORT[:3], "episodes=2", "baseline=true",
            f"hydra.run.dir={tmp_path / 'eval'}"])


def test_every_key_the_code_reads_is_in_the_composed_default_config(tmp_path):
    with recorded_reads() as seen:
        run_pipeline(tmp_path)
    assert len(seen) > 100  # the recorder sees the reads
    assert {"sim.neighbor.reset_share", "sim.sleep.after", "task.cabin_radius", "ppo.clip_grad"} <= seen
    assert keys_not_in(default_config(), seen) == []


def test_the_key_check_fails_for_a_key_deleted_from_conf(tmp_path, monkeypatch):
    """Delete sim.neighbor.reset_share (read by every SoilDEM) from a copy of conf/ that then stands for the
    defaults: the pipeline cannot run, and the key is named."""
    conf = tmp_path / "conf"
    shutil.copytree(C.CONF_DIR, conf)
    path = conf / "sim" / "default.yaml"
    data = yaml.safe_load(path.read_text())
    del data["neighbor"]["reset_share"]
    path.write_text(yaml.safe_dump(data))
    monkeypatch.setattr(C, "CONF_DIR", conf)
    C._composed_default.cache_clear()
    try:
        assert "reset_share" not in default_config().sim.neighbor
        with recorded_reads() as seen, pytest.raises(Exception, match="reset_share"):
            run_pipeline(tmp_path, conf)
        assert "sim.neighbor.reset_share" in keys_not_in(default_config(), seen)
    finally:
        monkeypatch.undo()
        C._composed_default.cache_clear()


# --- configs saved with older checkpoints ------------------------------------------------------------------------


def test_the_shipped_policys_config_is_upgraded_on_load():
    saved = yaml.safe_load(E.SHIPPED_POLICY.with_suffix(".yaml").read_text())
    missing = keys_not_in(OmegaConf.create(saved), ["ppo.clip_grad", "task.energy", "logger.validate_interval",
                                                    "sim.neighbor.reset_share", "teacher_policy"])
    assert missing  # it predates these options
    ckpt = load_checkpoint(E.SHIPPED_POLICY)
    cfg = OmegaConf.create(ckpt["config"])
    assert keys_not_in(cfg, missing) == []
    assert cfg.ppo.clip_grad == default_config().ppo.clip_grad  # what the code did before the option existed
    assert cfg.ppo.lr == saved["ppo"]["lr"]  # the saved values win
    assert cfg.env_factory == "rockrl.task.env:make_env"  # a module path of the older layout names its new place
    C.validate(cfg)
    assert upgrade_saved(ckpt["config"]) == ckpt["config"]  # once is enough
    assert saved["sim"]["neighbor"]["rebuild"] == "adaptive" and "rebuild" not in cfg.sim.neighbor  # a retired key


def test_a_saved_config_drops_the_keys_of_retired_options():
    """A config saved by an engine that had them still loads: each of RETIRED_KEYS is dropped, whatever its value,
    the keys around it are kept, and the result holds the composed default's keys, no more."""
    def keys(node, prefix=""):
        return {k for key, v in node.items()
                for k in (keys(v, f"{prefix}{key}.") if isinstance(v, dict) else [f"{prefix}{key}"])}

    default = OmegaConf.to_container(default_config(), resolve=True)
    saved = OmegaConf.to_container(default_config(), resolve=True)
    for key in C.RETIRED_KEYS:
        *path, leaf = key.split(".")
        node = saved
        for part in path:
            node = node[part]
        assert leaf not in node, key  # not an option of this engine
        node[leaf] = "fixed"
    saved["sim"]["neighbor"]["skin"] = 0.75
    upgraded = upgrade_saved(saved)
    assert keys(upgraded) == keys(default)
    assert upgraded["sim"]["neighbor"]["skin"] == 0.75
    C.validate(OmegaConf.create(upgraded))


def test_a_saved_config_moves_the_interface_frictions_into_its_material():
    """A config saved while the soil's friction on steel and rock were sim.contact's (MOVED_KEYS) loads as it ran:
    each value moves to material.interface (the saved material's), and sim.contact no longer holds it."""
    default = OmegaConf.to_container(default_config(), resolve=True)
    saved = OmegaConf.to_container(default_config(["material=sand"]), resolve=True)
    del saved["material"]["interface"]  # not in a material saved then
    saved["sim"]["contact"].update(steel_friction=0.5, rock_soil_friction=0.65)
    upgraded = upgrade_saved(saved)
    assert upgraded["material"]["name"] == "sand"
    assert upgraded["material"]["interface"] == {"steel_friction": 0.5, "rock_friction": 0.65}
    assert "steel_friction" not in upgraded["sim"]["contact"] and "rock_soil_friction" not in upgraded["sim"]["contact"]
    assert upgraded["sim"]["contact"] == default["sim"]["contact"]
    C.validate(OmegaConf.create(upgraded))
    assert upgrade_saved(upgraded) == upgraded  # once is enough


def test_the_shipped_policy_fine_tunes_resumes_and_evaluates(tmp_path):
    """At sim=ci on the CPU: init_from starts a new run from the shipped weights; a checkpoint that carries the
    shipped config as it was saved (the shipped file has no optimizer state, so the fine-tuned run lends its) resumes;
    evaluate runs the shipped policy."""
    if not E.SHIPPED_POLICY.is_file():
        pytest.skip(f"no shipped policy at {E.SHIPPED_POLICY}")
    tuned = tmp_path / "tuned"
    T.main([*SHORT, f"init_from={E.SHIPPED_POLICY}", "ppo.total_steps=12", f"hydra.run.dir={tuned}"])
    assert load_checkpoint(tuned)["frames"] == 12
    shipped = load_checkpoint(E.SHIPPED_POLICY)
    state = {**load_checkpoint(tuned), "policy": shipped["policy"], "value": shipped["value"],
             "frames": shipped["frames"], "iteration": shipped["iteration"], "choices": shipped["choices"],
             "config": yaml.safe_load(E.SHIPPED_POLICY.with_suffix(".yaml").read_text())}  # as saved, not upgraded
    run = tmp_path / "shipped"
    save_checkpoint(run / "checkpoints" / "last.pt", state)
    ci = [f"sim.{k}={v}" for k, v in (("particle.radius", 0.14), ("bed_bank.size", 1), ("bed_bank.settle_time", 1.0),
                                        ("num_envs", 2))]  # sim=ci's values: a resumed run keeps its groups
    frames, iteration = int(shipped["frames"]), int(shipped["iteration"])
    # one more iteration of 12 frames (the run's iterations count total_steps / frames_per_batch)
    T.main([*SHORT[1:], *ci, f"resume={run}", f"ppo.total_steps={12 * (iteration + 1)}", "ppo.frames_per_batch=12",
            f"hydra.run.dir={tmp_path / 'resumed'}"])
    resumed = load_checkpoint(run)
    assert (resumed["iteration"], resumed["frames"]) == (iteration + 1, frames + 12)
    E.main([f"checkpoint={E.SHIPPED_POLICY}", *SHORT[:3], "episodes=2", f"hydra.run.dir={tmp_path / 'eval'}"])
    assert (tmp_path / "eval" / "eval.json").is_file()
