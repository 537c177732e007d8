"""Config composition, validation and run-time resolution (rockrl.config), statistics (rockrl.util.stats)."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose as hydra_compose
from hydra import initialize_config_dir

from rockrl.config import CONF_DIR, compose, resolve_runtime
from rockrl.util.errors import ConfigError
from rockrl.util.stats import EpisodeWindow, ema_smooth, mean_std, wilson_interval

def make_conf_copy(dst: Path) -> Path:
    """A copy of conf/ at ``dst``, for tests that add or break config files without touching the real one."""
    shutil.copytree(CONF_DIR, dst)
    return dst


@pytest.fixture(scope="module")
def conf_dir(tmp_path_factory):
    return make_conf_copy(tmp_path_factory.mktemp("conf") / "conf")


def choices(conf_dir, overrides):
    with initialize_config_dir(str(conf_dir), version_base="1.3"):
        cfg = hydra_compose("config", overrides=overrides, return_hydra_config=True)
    return dict(cfg.hydra.runtime.choices), cfg


def test_default_config_is_the_papers(conf_dir):
    cfg = compose([], conf_dir)
    t, r, p = cfg.task, cfg.randomization, cfg.ppo
    assert (t.horizon, t.w1, t.w2, t.w3, t.w4, t.w5) == (500, 13.0, 8.0, 3 * 200.0**2, 12.0, 1.0)
    assert (t.goal_reward, t.delta_prox, t.delta_tilt, t.x_truncate, t.y_truncate) == (5.0, 0.2, 0.1, -13.0, 1.0)
    assert list(t.action_scale) == [0.3, 0.3, 0.2]
    assert t.rock_thrown_speed > math.sqrt(2 * 9.81 * r.drop_height)  # the initial drop is never "thrown"
    assert list(r.goal_mean) == [-7.0, 1.5] and (r.goal_std, r.goal_disc_radius) == (0.1, 0.3)
    assert (r.rock_density_mean, r.rock_density_std, list(r.rock_x_range), r.drop_height) == (2000.0, 85.0, [-11.5, -8.0], 0.5)
    assert list(p.hidden_sizes) == [128, 128] and p.activation == "tanh"
    assert (p.gamma, p.gae_lambda, p.lr, p.entropy_coef, p.value_coef) == (0.99, 0.95, 3e-4, 3e-4, 0.5)
    assert (p.max_grad_norm, p.clip_epsilon, p.epochs, p.minibatch_size, p.total_steps) == (0.5, 0.2, 4, 128, 15_000_000)
    assert cfg.scenario.name == "training" and cfg.seed == 0 and cfg.device == "auto"


def test_gpu_preset_inherits_paper_and_batches_for_many_envs(conf_dir):
    cfg = resolve_runtime(compose(["ppo=gpu", "sim.num_envs=4096", "device=cpu"], conf_dir))
    p = cfg.ppo
    assert p.name == "gpu" and list(p.hidden_sizes) == [128, 128] and p.gamma == 0.99 and p.clip_epsilon == 0.2
    assert p.frames_per_batch == 4096 * 32 and p.num_minibatches == 4 and p.lr_schedule == "linear"


@pytest.mark.parametrize("scenario,material,rocks,mode", [
    ("training", "dirt", "train", "policy"), ("unseen_rocks", "dirt", "unseen", "policy"),
    ("sand", "sand", "train", "policy"), ("human", "dirt", "train", "human")])
def test_scenario_overlays_select_material_and_rocks(conf_dir, scenario, material, rocks, mode):
    ch, cfg = choices(conf_dir, [f"+scenario={scenario}", "ppo.lr=1e-4", "sim.num_envs=2048"])
    assert (ch["material"], ch["rocks"], ch["scenario"]) == (material, rocks, scenario)
    assert cfg.scenario.name == scenario and cfg.scenario.mode == mode
    assert cfg.ppo.lr == 1e-4 and cfg.sim.num_envs == 2048  # ordinary overrides still apply
    assert compose([f"scenario={scenario}"], conf_dir).scenario.name == scenario  # "+" is optional


def test_scenario_all_lists_the_policy_scenarios(conf_dir):
    cfg = compose(["scenario=all"], conf_dir)
    assert list(cfg.scenario.members) == ["training", "unseen_rocks", "sand"]


@pytest.mark.parametrize("override,key", [
    ("ppo.lr=-1", "ppo.lr"), ("sim.num_envs=0", "sim.num_envs"), ("task.horizon=0", "task.horizon"),
    ("ppo.epochs=1.5", "ppo.epochs"), ("ppo.lr=abc", "ppo.lr"), ("+ppo.foo=1", "ppo.foo"), ("ppo.foo=1", "ppo.foo"),
    ("+foo=1", "foo"), ("material=doesnotexist", "material/doesnotexist"), ("task.action_scale=[0.3,0.3]", "task.action_scale"),
    ("ppo.minibatch_size=null", "ppo.minibatch_size"), ("env_factory=nocolon", "env_factory"),
    # moved keys: the message names the new place
    ("sim.contact.steel_friction=0.5", "moved to material.interface.steel_friction"),
    ("+sim.contact.rock_soil_friction=0.5", "moved to material.interface.rock_friction")])
def test_bad_override_is_a_one_line_config_error_naming_the_key(conf_dir, override, key):
    with pytest.raises(ConfigError) as err:
        resolve_runtime(compose([override], conf_dir))
    msg = str(err.value)
    assert key in msg and "\n" not in msg


def test_resolve_runtime_on_cpu(conf_dir):
    cfg = resolve_runtime(compose(["device=cpu"], conf_dir))
    assert (cfg.device, cfg.sim.device, cfg.sim.num_envs, cfg.episodes) == ("cpu", "cpu", 4, 4)
    assert cfg.ppo.frames_per_batch == 2048 * 4  # SB3 n_steps per env
    small = resolve_runtime(compose(["device=cpu", "sim=ci", "ppo.total_steps=4096"], conf_dir))
    assert small.sim.num_envs == 2 and small.ppo.frames_per_batch == 4096  # capped at total_steps
    odd = resolve_runtime(compose(["device=cpu", "sim.num_envs=3", "ppo.total_steps=100"], conf_dir))
    assert odd.ppo.frames_per_batch == 102  # ceil(100 / 3) steps per env


def test_cli_bad_override_prints_one_line_and_exits_2(conf_dir):
    repo = CONF_DIR.parent
    proc = subprocess.run([sys.executable, "-m", "rockrl.train", "--config-dir", str(conf_dir), "ppo.lr=-1"],
                          cwd=repo, capture_output=True, text=True, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "warp" not in ln.lower()
             and not ln.startswith(" ")]
    assert proc.returncode == 2, proc.stderr
    assert lines == ["error: ppo.lr: must be > 0, got -1.0"], proc.stderr


def test_slurm_launcher_config_composes(conf_dir):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    with initialize_config_dir(str(conf_dir), version_base="1.3"):
        cfg = hydra_compose("config", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
    assert cfg.hydra.launcher.gpus_per_node == 1 and "submitit" in cfg.hydra.launcher._target_.lower()


# --- statistics -------------------------------------------------------------------------------


def test_wilson_interval_matches_hand_calculation():
    # k=8, n=10, z=1.959964, z^2=3.841459: centre = (0.8 + z^2/20)/(1 + z^2/10) = 0.99207/1.384146 = 0.716740,
    # half = z sqrt(0.016 + z^2/400)/(1 + z^2/10) = 1.959964*0.160011/1.384146 = 0.226578 -> [0.490162, 0.943318]
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.490162, abs=2e-6) and high == pytest.approx(0.943318, abs=2e-6)
    # k=0: [0, z^2/(n+z^2)] = [0, 3.841459/13.841459] = [0, 0.277533]
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.277533, abs=2e-6)
    assert wilson_interval(10, 10)[0] == pytest.approx(1 - 0.277533, abs=2e-6)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_mean_std_smoothing_and_window():
    assert mean_std([1.0, 2.0, 3.0, float("nan")]) == (2.0, 1.0)  # sample std, NaN ignored
    s = ema_smooth([1.0, 2.0, float("nan"), 4.0], weight=0.9)
    assert s[0] == 1.0 and s[1] == pytest.approx(1.1) and s[2] == pytest.approx(1.1) and s[3] == pytest.approx(1.39)
    w = EpisodeWindow(3)
    w.add(success=[1, 0], ret=[1.0, 2.0])
    w.add(success=[1, 1], ret=[3.0, 4.0])
    assert w.total == 4 and w.mean("success") == pytest.approx(2 / 3) and w.mean("ret") == 3.0  # last 3 only
    w2 = EpisodeWindow(1)
    w2.load_state_dict(w.state_dict())
    assert w2.total == 4 and w2.mean("ret") == 3.0


def test_fast_preset_halves_the_soil_substeps_and_keeps_the_default_rock_step(conf_dir):
    """sim=fast: dt 0.2 t_c with the implicit dashpots, and 2 rock substeps, so the rock steps as at the default."""
    from rockrl.sim.materials import SoilMaterial

    def steps(over):
        c = compose(over, conf_dir)
        mat = SoilMaterial.for_sim(c.material, c.sim)
        n = math.ceil(1.0 / float(c.sim.control_hz) / mat.stable_dt)
        return c, n, 1.0 / float(c.sim.control_hz) / n / int(c.sim.contact.rock_substeps)

    default, n_default, rock_dt_default = steps([])
    fast, n_fast, rock_dt_fast = steps(["sim=fast"])
    assert fast.sim.contact_damping == "implicit" and default.sim.contact_damping == "explicit"
    assert n_fast == 14 and n_default == 28
    assert rock_dt_fast == pytest.approx(rock_dt_default, rel=1e-9)


def test_a_users_scenario_file_from_a_search_path_composes(tmp_path):
    """Scenarios are an open group: a file of the user's own, found through hydra.searchpath, composes and its
    defaults list picks the groups (here sand and the unseen rocks); a bad name is a one-line error."""
    from rockrl.config import compose
    from rockrl.util.errors import ConfigError

    (tmp_path / "scenario").mkdir()
    (tmp_path / "scenario" / "my_site.yaml").write_text(
        "# @package _global_\ndefaults:\n  - override /material: sand\n  - override /rocks: unseen\n"
        "scenario:\n  name: my_site\n  mode: policy\n  members: []\n")
    cfg = compose([f"hydra.searchpath=[file://{tmp_path}]", "+scenario=my_site", "sim=ci"])
    assert cfg.scenario.name == "my_site"
    assert cfg.material.name == "sand" and cfg.rocks == compose(["rocks=unseen", "sim=ci"]).rocks
    with pytest.raises(ConfigError, match="scenario.name"):
        compose([f"hydra.searchpath=[file://{tmp_path}]", "+scenario=my_site", "scenario.name=my site"])
