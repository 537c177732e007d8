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


# --- stiffness: particle.stiffness_scale to the table's E, in sequence -----------------------------------------


def _power_law(e1: float, exponent: float, calls: list):
    def measure(m):  # a packing whose modulus grows as scale^exponent (dirt's oedometer: ~0.4)
        calls.append(m.stiffness_scale)
        return e1 * m.stiffness_scale ** exponent

    return measure


def test_stiffness_fit_finds_the_scale_of_the_tables_modulus():
    m = material("dirt")  # table E 1.0 MPa; this packing: 0.43 MPa at k_n x1, E ~ s^0.4 -> s = 8.2 meets it
    calls = []
    res = F.fit_stiffness(m, _power_law(0.43e6, 0.4, calls), 1.0, [0.2, 20.0], 0.25, 4)
    assert res["within_tolerance"] and calls[0] == 1.0 and len(calls) <= 4
    fitted = res["fitted"]
    assert abs(fitted["youngs_modulus_pa"] / 1.0e6 - 1.0) <= 0.25 and fitted["stiffness_scale"] > 3.0
    # the cost: dt ~ 1/sqrt(k_n), so the substeps per 60 Hz control step grow as ~sqrt(scale)
    first = res["candidates"][0]
    assert first["substeps_per_control_step"] == math.ceil(1.0 / 60.0 / m.stable_dt) == m.substeps_per(1.0 / 60.0)
    assert fitted["dt_s"] == pytest.approx(first["dt_s"] / math.sqrt(fitted["stiffness_scale"]), rel=1e-6)
    assert res["substeps_ratio"] == pytest.approx(math.sqrt(fitted["stiffness_scale"]), rel=0.1)


def test_stiffness_fit_stops_at_its_bound_and_says_the_table_is_out_of_reach():
    calls = []
    res = F.fit_stiffness(material("dirt"), _power_law(0.43e6, 0.4, calls), 1.0, [0.5, 2.0], 0.25, 6)
    assert calls == [1.0, 2.0] and not res["within_tolerance"]  # no third run at the same bound
    assert res["fitted"]["stiffness_scale"] == 2.0
    with pytest.raises(ConfigError, match="^fitting.bounds.stiffness_scale"):
        F.fit_stiffness(material("dirt"), _power_law(1e6, 0.4, []), 1.0, [1.5, 3.0], 0.25, 4)  # start outside


def test_fit_with_stiffness_writes_the_fitted_scale_and_its_cost(tmp_path, monkeypatch):
    """run_fit with fitting.stiffness: the shear fit's values, then the stiffness scale, in the preset and the report;
    the shear history keeps its candidates as measured. The shear fit and the oedometer are stand-ins here (the
    real ones are tested above and in test_calibration.py)."""
    cand = {"values": {"cohesion_scale": 1.3}, "friction_angle_rad": 0.70, "cohesion_pa": 2100.0,
            "friction_angle_std_rad": 0.0, "cohesion_std_pa": 0.0, "ci95_friction_angle_rad": 0.01,
            "ci95_cohesion_pa": 100.0}
    shear = {"resolved": True, "material": "dirt", "size": "small", "device": "cpu", "fit": True,
             "params": ["cohesion_scale"], "match": ["cohesion_pa"], "start": cand, "fitted": cand,
             "within_tolerance": True, "targets": {"friction_angle_rad": 0.70, "cohesion_pa": 2100.0},
             "tolerance": {"friction_angle_rad": 0.03, "cohesion_pa": 315.0}, "seeds": 1,
             "normal_stresses_pa": [2000.0], "envs_per_generation": 1, "particles_per_env": 1, "shear": {},
             "generations": [{"generation": 0, "wall_s": 1.0, "healthy": True, "candidates": [cand]}], "wall_s": 1.0}
    monkeypatch.setattr(F, "fit_particles", lambda cfg, material, device: shear)
    seen = []

    def oedometer(m, sim, cfg, device, seed):  # E ~ k_n^0.5 from 0.5 MPa at the preset's own k_n
        seen.append((m.stiffness_scale, m.cohesion_scale))
        return {"youngs_modulus_pa": 0.5e6 * m.stiffness_scale ** 0.5}

    monkeypatch.setattr(F, "oedometer", oedometer)
    cfg = compose(["material=dirt", "size=small", "fit=true", "fitting.stiffness=true"], config_name="calibrate",
                  check=False)
    res = F.run_fit(cfg, C.load_material(cfg), "cpu", tmp_path)
    assert seen[0] == (1.0, pytest.approx(1.3)) and len(seen) == 2  # at the shear fit's cohesion scale; x4 = 1 MPa
    assert res["stiffness_fit"]["within_tolerance"] and res["fitted"]["values"]["stiffness_scale"] == pytest.approx(4.0)
    assert "stiffness_scale" not in res["generations"][0]["candidates"][0]["values"]
    preset = OmegaConf.load(tmp_path / "dirt.yaml")
    assert preset.particle.stiffness_scale == pytest.approx(4.0) and preset.particle.cohesion_scale == 1.3
    md = (tmp_path / "calibration.md").read_text()
    assert "| stiffness_scale | E (Pa) | dt (s) | substeps per control step |" in md and "x2.0" in md
