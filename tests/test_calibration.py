"""Soil calibration: rig kernels against analytic statics, measurement helpers against exact
geometry, and the calibrated presets against their tables at a reduced size (CI).

Reduced-size bounds (the full ``size=small`` run meets the issue's windows, see CALIBRATION.md): a
1.28 m shear box with 4 normal stresses sheared at 0.08 m/s has a larger scatter, so here
friction angle +-0.10 rad of the table, dirt cohesion 2100 Pa +-50 %, sand |c| < 2500 Pa (the fit's
intercept scatters by ~+-1.5 kPa at this size: seeds 0/1 gave 2.1/0.7 kPa for sand, 1.5/2.3 kPa for dirt;
sand's lack of cohesion is checked directly by its cut slumping), interior bulk density +-7 % of
1474 kg/m^3; dirt's 0.4 m cut stands, sand's slumps.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from rockrl import calibrate as C
from rockrl.config import compose
from rockrl.sim.materials import SoilMaterial, load_material_cfg
from rockrl.util.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SIM = OmegaConf.load(ROOT / "conf" / "sim" / "default.yaml")


def material(name="dirt", radius=0.08, poly=0.1):
    return SoilMaterial.from_cfg(load_material_cfg(name), radius, poly, 0.1, "explicit")


# --- measurement helpers ---------------------------------------------------------------------------
def test_slab_sphere_volume_exact_caps():
    r = 0.1
    full = 4.0 / 3.0 * math.pi * r**3
    assert C.slab_sphere_volume([0.0], [r], -1.0, 1.0)[0] == pytest.approx(full, rel=1e-12)
    assert C.slab_sphere_volume([0.0], [r], 0.0, 1.0)[0] == pytest.approx(0.5 * full, rel=1e-12)
    h = 0.03  # cap of height h: pi h^2 (3r - h) / 3
    assert C.slab_sphere_volume([0.0], [r], r - h, 1.0)[0] == pytest.approx(math.pi * h * h * (3 * r - h) / 3)
    assert C.slab_sphere_volume([0.5], [r], -1.0, 0.0)[0] == 0.0
    # simple cubic packing of touching spheres: solid fraction pi/6 in any slab of whole periods
    z = np.arange(-20, 21) * 2 * r
    v = C.slab_sphere_volume(z, np.full(z.size, r), -0.37, -0.37 + 10 * 2 * r).sum()
    assert v / (10 * (2 * r) ** 3) == pytest.approx(math.pi / 6, rel=1e-9)


def test_wall_lattices_hold_the_smallest_grain():
    """No gap in a tube wall or a disk lets the smallest soil sphere through (square lattice of touching
    spheres: the largest hole admits a sphere of radius (sqrt 2 - 1) r)."""
    m = material()
    r = m.particle_radius
    walls = C.tube_walls(0.0, 1.0, -0.5, 0.5, r, 1.0, r)
    # the x = 0 wall: sample its plane densely; the nearest centre is never farther than r + r_min
    face = walls[np.isclose(walls[:, 0], -r)]
    yy, zz = np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(r, 1.0, 41), indexing="ij")
    pts = np.stack([np.full(yy.size, -r), yy.ravel(), zz.ravel()], axis=1)
    nearest = np.min(np.linalg.norm(pts[:, None] - face[None], axis=2), axis=1)
    assert nearest.max() <= math.sqrt(2.0) * r + 1e-9 < r + m.min_radius
    disk = C.disk_lattice((0.0, 0.0), 0.79, 0.5, r)
    assert np.all(np.hypot(disk[:, 0], disk[:, 1]) <= 0.79 - r + 1e-9)
    assert len(disk) > 0.7 * math.pi * (0.79 - r) ** 2 / (2 * r) ** 2


def test_critical_cut_height_of_a_known_table():
    """H_c = 4c/gamma tan(45 deg + phi/2): the loam of the issue's example (c 800 Pa, rho 1600 kg/m^3,
    phi 0.60 rad) has H_c = 4 * 800 / (1600 * 9.81) * tan(62.19 deg) = 0.2039 * 1.8958 = 0.3865 m; dirt's table 1.2488 m."""
    cfg = load_material_cfg("dirt")
    cfg.macro.cohesion_pa, cfg.macro.density_kg_m3, cfg.macro.internal_friction_rad = 800.0, 1600.0, 0.60
    loam = SoilMaterial.from_cfg(cfg, 0.08, 0.1, 0.1, "explicit")
    assert C.critical_cut_height(loam, 9.81) == pytest.approx(0.3865, abs=2e-4)
    assert C.critical_cut_height(material("dirt"), 9.81) == pytest.approx(1.2488, abs=2e-4)
    assert C.critical_cut_height(material("sand"), 9.81) == 0.0
    assert C.critical_cut_height(loam, 3.71) == pytest.approx(C.critical_cut_height(loam, 9.81) * 9.81 / 3.71)  # 1/g


def test_cut_expectation_has_a_no_verdict_band():
    assert C.cut_expectation(0.4, 1.2488, 0.25) == "stands"  # dirt's 0.4 m bed wall
    assert C.cut_expectation(0.4, 0.3865, 0.25) == "no verdict"  # the loam: borderline
    assert C.cut_expectation(0.4, 0.0, 0.25) == "collapses"  # cohesionless
    assert C.cut_expectation(0.28, 0.3865, 0.25) == "stands"
    assert C.cut_expectation(0.49, 0.3865, 0.25) == "collapses"
    tol = {"friction_angle_rad": 0.05, "cohesion_fraction": 0.25, "cohesionless_pa": 500.0, "density_fraction": 0.05,
           "youngs_fraction": 0.25, "cut_band_fraction": 0.25}
    assert C.targets(material("dirt"), tol, 0.4, 9.81)["vertical_cut"] == "stands"
    assert C.targets(material("sand"), tol, 0.4, 9.81)["vertical_cut"] == "collapses"


@pytest.mark.parametrize("override, field", [
    ("material.macro.cohesion_pa=-10.0", "material.macro.cohesion_pa"),
    ("material.macro.internal_friction_rad=0.0", "material.macro.internal_friction_rad"),
    ("material.macro.internal_friction_rad=1.5708", "material.macro.internal_friction_rad"),
    ("material.macro.density_kg_m3=0.0", "material.macro.density_kg_m3"),
    # the particle density is density / solid_fraction: a bulk density above it is a solid fraction > 1
    ("material.particle.solid_fraction=1.2", "material.particle.solid_fraction"),
    ("material.macro.youngs_modulus_pa=0.0", "material.macro.youngs_modulus_pa"),
])
def test_bad_macro_table_names_field_and_file(override, field):
    with pytest.raises(ConfigError) as exc:
        C.load_material(_composed("dirt", [override]))
    msg = str(exc.value)
    assert "\n" not in msg and field in msg and str(ROOT / "conf" / "material" / "dirt.yaml") in msg


# --- rig kernels -------------------------------------------------------------------------------------
def _rig(mat, pos, group, gravity):
    pos = np.asarray(pos, float)[None]
    rad = np.full(pos.shape[:2], mat.particle_radius)
    box = {"x_min": -2.0, "x_max": 2.0, "y_half_width": 2.0, "z_bottom": -2.0, "height": 4.0}
    return C.Rig(mat, pos, rad, np.asarray(group, np.int32), box, SIM, "cpu", gravity=gravity)


def test_reaction_on_a_fixed_group_is_the_weight_it_carries():
    """A free sphere resting on a frozen one: the frozen group's contact reaction is -m g (statics),
    and the free sphere sits at the elastic overlap m g / k_n."""
    mat = material("sand", poly=0.0)
    r = mat.particle_radius
    rig = _rig(mat, [[0, 0, 0], [0, 0, 2 * r + 1e-3]], [C.FIXED, C.FREE], (0.0, 0.0, -9.81))
    rig.run(1.5)
    rig.mean_reaction()
    rig.run(0.2)
    rea = rig.mean_reaction()[0]
    weight = mat.mass_of(r) * 9.81
    assert rea[C.FIXED, 2] == pytest.approx(-weight, rel=2e-3)
    z = rig.state()["pos"][0, 1, 2]
    assert 2 * r - z == pytest.approx(weight / mat.k_normal, rel=2e-2)


def test_moving_group_follows_its_drive_exactly():
    mat = material("sand", poly=0.0)
    rig = _rig(mat, [[0, 0, 0], [1.0, 0, 0]], [C.MOVING, C.FREE], (0.0, 0.0, 0.0))
    rig.set_drive((0.05, 0.0, -0.02))
    steps = 500
    for _ in range(steps):
        rig.substep()
    p = rig.state()["pos"][0]
    t = steps * rig.dt
    np.testing.assert_allclose(p[0], [0.05 * t, 0.0, -0.02 * t], atol=1e-6)
    np.testing.assert_allclose(p[1], [1.0, 0.0, 0.0], atol=1e-7)  # free, no gravity, no contact


def test_lid_servo_reaches_and_holds_the_normal_force():
    """LID sphere pressing a free sphere onto a fixed one (no gravity): the PI servo settles on the target
    force, and the two contacts in series are compressed by F / k_n each."""
    mat = material("sand", poly=0.0)
    r = mat.particle_radius
    rig = _rig(mat, [[0, 0, 0], [0, 0, 2 * r], [0, 0, 4 * r + 0.01]], [C.FIXED, C.FREE, C.LID], (0.0, 0.0, 0.0))
    target = 200.0
    rig.lid_target_force.assign(np.array([target], np.float32))
    rig.servo_time = 0.02
    rig.servo_gain = 1.0 / (rig.servo_time * 0.5 * mat.k_normal)
    rig.servo_max_speed = 0.3
    rig.approach_speed = 0.1
    rig.run(0.6)
    rig.mean_reaction()
    rig.run(0.1)
    rea = rig.mean_reaction()[0]
    assert rea[C.LID, 2] == pytest.approx(target, rel=1e-2)
    assert rea[C.FIXED, 2] == pytest.approx(-target, rel=1e-2)
    p = rig.state()["pos"][0, :, 2]
    assert 4 * r - (p[2] - p[0]) == pytest.approx(2 * target / mat.k_normal, rel=2e-2)


# --- calibrated presets (CI size) ------------------------------------------------------------------
CI_SIZE = [
    "sizes.small.shear.length=1.28", "sizes.small.shear.width=1.28",
    "sizes.small.shear.normal_stresses_pa=[3000.0,7000.0,11000.0,15000.0]", "sizes.small.shear.replicates=1",
    "sizes.small.shear.max_displacement_fraction=0.12", "sizes.small.shear.samples=24",
    "sizes.small.shear.shear_speed=0.08",
    "sizes.small.density.length=1.6", "sizes.small.density.width=1.6",
    "sizes.small.repose.height=1.2", "sizes.small.repose.duration=2.0",
    "sizes.small.cut.duration=1.5",
    "sizes.small.stiffness.replicates=1", "sizes.small.stiffness.stresses_pa=[4000.0,8000.0,12000.0]",
]


def _composed(name, extra=()):
    return compose([f"material={name}", "size=small", *CI_SIZE, *extra], config_name="calibrate", check=False)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """``run(name)`` -> (C.calibrate result, run dir) of preset ``name`` at the CI size, run once per module: the
    preset test judges it, the oedometer test takes dirt's stiffness at k_n x1 from it."""
    runs = {}

    def run(name):
        if name not in runs:
            out = tmp_path_factory.mktemp(f"calibrate_{name}")
            runs[name] = (C.calibrate(_composed(name), out), out)
        return runs[name]

    return run


@pytest.mark.parametrize("name", ["dirt", "sand"])
def test_calibrated_preset_stays_within_bounds(name, calibrated):
    res, tmp_path = calibrated(name)
    saved = json.loads((tmp_path / "calibration.json").read_text())
    for key in ("material", "friction_angle_rad", "cohesion_pa", "bulk_density_kg_m3", "angle_of_repose_rad",
                "vertical_cut_stands", "vertical_cut"):
        assert key in saved
    assert (tmp_path / "calibration.png").stat().st_size > 0
    table = {"dirt": (0.70, 2100.0), "sand": (0.68, 0.0)}[name]
    assert abs(res["friction_angle_rad"] - table[0]) <= 0.10
    if table[1] > 0:
        assert 0.5 * table[1] <= res["cohesion_pa"] <= 1.5 * table[1]
    else:
        assert abs(res["cohesion_pa"]) < 2500.0
    assert abs(res["bulk_density_kg_m3"] / 1474.0 - 1.0) <= 0.07
    assert res["vertical_cut_stands"] is (name == "dirt")
    assert res["targets"]["vertical_cut"] == ("stands" if name == "dirt" else "collapses")
    assert res["pass"]["vertical_cut"]
    assert 0.3 < res["angle_of_repose_rad"] < 1.2
    assert res["shear"]["healthy"] and res["repose"]["healthy"] and res["cut"]["healthy"]
    # the oedometer: a plausible modulus (the judged window is the table's +-25 %; CALIBRATION.md has the figures)
    assert res["stiffness"]["healthy"] and 0.1 < res["youngs_modulus_pa"] / 1.0e6 < 2.0
    assert "Young's modulus" in (tmp_path / "calibration.md").read_text()


def test_upper_frame_floats_in_direct_shear():
    """The split box's upper frame floats in z once the specimen is consolidated (C.float_upper_frame): in gravel
    (stiff, rough grains), which wedged in the former fixed frame (whose vertical reaction reached several times the
    normal load, CALIBRATION.md), the frame carries < 10 % of the normal load sigma A at the peak and on average over
    the shear, rises with the dilating specimen, and no grain leaves the box through the frames' widening gap. CI box
    (1.28 m), two specimens."""
    cfg = _composed("gravel", ["sizes.small.shear.samples=12"])
    mat, sc = C.load_material(cfg), cfg.sizes.small.shear
    spec = C.prepare_specimen(mat, cfg.sim, float(sc.length), float(sc.width), float(sc.height), [0, 1], "cpu")
    sh = C.shear_box(mat, cfg.sim, sc, spec, [3000.0, 15000.0], "cpu")
    assert sh["healthy"]
    assert np.all(np.abs(sh["frame_load_fraction_at_peak"]) < 0.10)
    load = np.array([3000.0, 15000.0]) * float(sc.length) * float(sc.width)
    mean_frame = np.abs(np.mean(sh["curves"]["frame_vertical_force_n"], axis=1)) / load
    assert np.all(mean_frame < 0.10)
    assert np.all(sh["frame_rise_m"] > 0.25 * mat.particle_radius)  # 2 cm: dilation lifts the frame
    assert np.all(sh["escaped_grains"] <= 2)  # of 461 grains each


def test_cli_bad_table_is_one_line_error_naming_the_file(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rockrl.calibrate", "material=sand", "material.macro.cohesion_pa=-1.0",
                          f"hydra.run.dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    err = [ln for ln in out.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "material.macro.cohesion_pa" in err[0] and "conf/material/sand.yaml" in err[0]


def test_cli_bad_input_is_one_line_error(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rockrl.calibrate", "material=dirt", "size=huge",
                          f"hydra.run.dir={tmp_path}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    err = [ln for ln in out.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "size" in err[0]


# --- stiffness: the oedometer ----------------------------------------------------------------------
def test_oedometric_to_youngs_modulus():
    assert C.oedometric_to_youngs(1.0e6, 0.0) == pytest.approx(1.0e6)  # no lateral coupling: E = M
    assert C.oedometric_to_youngs(1.0e6, 0.25) == pytest.approx(1.0e6 * 1.25 * 0.5 / 0.75)
    assert C.oedometric_to_youngs(1.0e6, 0.3) == pytest.approx(0.742857e6, rel=1e-5)


def test_oedometer_modulus_follows_the_particle_stiffness(calibrated):
    """Twice the particle stiffness k_n stiffens the packing, by less than twice: the contacts' elastic part scales
    with k_n, the grains' sliding and rolling (set by friction) does not (dirt at this size: x1.3 loading, x1.45
    unloading). The loading branch, which rearranges grains, is softer than the unloading one; the strain grows
    with each load step and partly recovers on unloading. k_n x1 is the dirt preset's own oedometer (the same
    specimen, seed and levels as this test's C.oedometer call)."""
    cfg = _composed("dirt", ["material.particle.stiffness_scale=2.0"])
    one = calibrated("dirt")[0]["stiffness"]
    two = C.oedometer(C.load_material(cfg), cfg.sim, cfg.sizes.small.stiffness, "cpu", int(cfg.seed))
    assert one["healthy"] and two["healthy"]
    ratio = two["constrained_modulus_unloading_pa"] / one["constrained_modulus_unloading_pa"]
    assert 1.2 < ratio < 2.3
    assert one["constrained_modulus_unloading_pa"] > one["constrained_modulus_pa"] > 0
    strain = np.asarray(one["strain"][0])
    assert np.all(np.diff(strain[:3]) > 0) and strain[3] < strain[2]  # loading compresses, unloading swells back
