"""The particle-block fit (python -m rockrl.calibrate fit=true): its bookkeeping, and one CPU fit at a reduced
size that brings dirt's cohesion_scale back from a start far below the shipped 1.2.

The fit test's rig (1.28 m box, 1 seed x 3 normal stresses 2-8 kPa per candidate, 2 candidates per generation) has
a seed scatter of c ~+-1.4 kPa per seed; the candidates share their specimens, so their differences are much smaller
than that.
The start (cohesion_scale 0.3, a quarter of the shipped value) measures far below the table, the fit must
end within the table's tolerance (2100 +- 315 Pa) on those specimens with the scale moved up by x2 or more.
Up to 5 generations: with the floating upper shear frame (27070e2) this box measures c 1590 Pa at scale 1.1, and
the CMA run of seed 1 needs its 4th generation (scale 1.19, c 1825 Pa); 3 were enough with the fixed frame.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from rockrl import calibrate as C
from rockrl import calibration_fit as F
from rockrl.config import compose
from rockrl.sim.materials import SoilMaterial, load_material_cfg
from rockrl.util.errors import ConfigError

TOL = {"friction_angle_rad": 0.03, "cohesion_fraction": 0.15, "cohesion_pa_below_1kpa": 150.0}


def material(name="dirt", **macro):
    cfg = load_material_cfg(name)
    for k, v in macro.items():
        cfg.macro[k] = v
    return SoilMaterial.from_cfg(cfg, 0.08, 0.1, 0.1, "explicit")


def test_tolerances_follow_the_table():
    assert F.fit_tolerances(material("dirt"), TOL) == (0.03, pytest.approx(315.0))
    assert F.fit_tolerances(material("dirt", cohesion_pa=800.0), TOL)[1] == 150.0  # below 1 kPa: absolute
    assert F.fit_tolerances(material("sand"), TOL)[1] == 150.0
    m = F.misfits(0.73, 2100.0 - 630.0, material("dirt"), TOL)
    assert m["friction_angle_rad"] == pytest.approx(1.0) and m["cohesion_pa"] == pytest.approx(-2.0)
    assert F.objective(m, ["cohesion_pa"]) == pytest.approx(4.0)
    assert F.objective(m, list(F.MATCHED)) == pytest.approx(5.0)


def test_fit_params_are_per_env_and_cohesion_needs_a_cohesive_table():
    assert F.fit_params(material("dirt"), ["friction", "cohesion_scale"]) == ["friction", "cohesion_scale"]
    assert F.fit_params(material("sand"), ["friction", "cohesion_scale"]) == ["friction"]
    assert F.fit_params(material("dirt"), ["friction", "rolling_friction"]) == ["friction", "rolling_friction"]
    with pytest.raises(ConfigError, match="fitting.params"):
        F.fit_params(material("dirt"), ["restitution"])  # global in SoilDEM: not batched over envs
    with pytest.raises(ConfigError, match="fitting.params"):
        F.fit_params(material("sand"), ["cohesion_scale"])


def test_fitted_preset_changes_only_the_fitted_values():
    cfg = load_material_cfg("dirt")
    out = F.fitted_preset(cfg, {"cohesion_scale": 1.23456})
    assert out["particle"]["cohesion_scale"] == 1.2346
    base = OmegaConf.to_container(cfg, resolve=True)
    base["particle"]["cohesion_scale"] = 1.2346
    assert out == base
    SoilMaterial.from_cfg(OmegaConf.create(out), 0.08, 0.1, 0.1, "explicit")  # a valid preset


FIT = ["material=dirt", "size=small", "fit=true", "material.particle.cohesion_scale=0.3",
       "fitting.params=[cohesion_scale]", "fitting.match=[cohesion_pa]", "fitting.seeds=1", "fitting.popsize=2",
       "fitting.max_generations=5", "fitting.sigma0=0.8",
       "sizes.small.fit_shear.normal_stresses_pa=[2000.0,5000.0,8000.0]"]


def test_fit_brings_cohesion_scale_back(tmp_path):
    res = C.calibrate(compose(FIT, config_name="calibrate", check=False), tmp_path)
    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved["generations"] and len(saved["generations"][0]["candidates"]) == 2
    assert all(g["healthy"] for g in saved["generations"])
    start, fitted = res["start"], res["fitted"]
    assert start["values"]["cohesion_scale"] == pytest.approx(0.3)  # the start is measured first
    assert start["cohesion_pa"] < 2100.0 - 2 * 315.0  # the perturbed start is far off the table
    assert abs(fitted["cohesion_pa"] - 2100.0) <= 315.0 and res["within_tolerance"]
    assert fitted["values"]["cohesion_scale"] >= 0.6  # moved up towards the shipped 1.2 by x2 or more
    preset = OmegaConf.load(tmp_path / "dirt.yaml")
    assert preset.particle.cohesion_scale == pytest.approx(fitted["values"]["cohesion_scale"], abs=1e-4)
    assert preset.particle.friction == 0.60 and preset.macro.cohesion_pa == 2100.0
    md = (tmp_path / "calibration.md").read_text()
    assert "generation 0" in md and "fitted" in md
    assert math.isnan(fitted["ci95_cohesion_pa"])  # one specimen seed (kept small for CI): no interval of the mean
