"""Analytic tests of the contact law (rockrl.sim.contact) through tiny SoilDEM systems, and of the
material mapping (rockrl.sim.materials)."""

import math

import numpy as np
import pytest

from rockrl.util.errors import ConfigError
from rockrl.sim.contact import (
    damping_ratio_for_restitution,
    damping_ratio_unclamped,
    make_contact_material,
    restitution_of_damping_ratio,
)
from rockrl.sim.dem import SoilDEM
from rockrl.sim.materials import SoilMaterial, load_material_cfg

G = 9.81
R = 0.1  # m
BOX = dict(x_min=-5.0, x_max=5.0, y_half_width=5.0, depth=5.0, surface_z=0.0)  # bottom at z = -5


def dirt(radius=R, **particle_overrides):
    cfg = load_material_cfg("dirt")
    for k, v in particle_overrides.items():
        cfg.particle[k] = v
    return SoilMaterial.for_sim(cfg, {"particle": {"radius": radius, "polydispersity": 0.0}})


def pair_system(mat, e, dt_per_tc=400):
    """Two equal spheres, no gravity, contact material with restitution e and no friction."""
    cm = make_contact_material(mat.k_normal, e, 2 / 7, 0.0)
    m = mat.mass_of(R)
    m_eff = 0.5 * m
    t_c = math.pi * math.sqrt(m_eff / mat.k_normal)
    dem = SoilDEM(1, 2, mat, BOX, dt=t_c / dt_per_tc, gravity=(0.0, 0.0, 0.0))
    dem.soil_soil = cm
    return dem, m_eff, t_c


def run_head_on(dem, v0, steps):
    gap = 1e-4
    pos = np.array([[-R - gap, 0.0, 0.0], [R + gap, 0.0, 0.0]])
    vel = np.array([[0.5 * v0, 0.0, 0.0], [-0.5 * v0, 0.0, 0.0]])
    dem.set_state(pos, vel)
    overlaps, rel_v = [], []
    for _ in range(steps):
        dem.substep()
        p = dem.pos.numpy()
        v = dem.vel.numpy()
        overlaps.append(2 * R - (p[1, 0] - p[0, 0]))
        rel_v.append(v[1, 0] - v[0, 0])
    return np.array(overlaps), np.array(rel_v)


def test_head_on_contact_time_and_peak_overlap_undamped():
    mat = dirt()
    dem, m_eff, t_c = pair_system(mat, e=1.0)
    v0 = 0.5
    overlaps, _ = run_head_on(dem, v0, 600)
    measured_tc = np.count_nonzero(overlaps > 0) * dem.dt
    omega = math.sqrt(mat.k_normal / m_eff)
    assert measured_tc == pytest.approx(t_c, rel=0.01)
    assert overlaps.max() == pytest.approx(v0 / omega, rel=0.01)
    assert dem.health().numpy()[0] == 0


@pytest.mark.parametrize("e", [0.9, 0.5, 0.2])
def test_restitution_from_damping_setting(e):
    mat = dirt()
    dem, _, _ = pair_system(mat, e)
    v0 = 0.5
    _, rel_v = run_head_on(dem, v0, 600)
    # rel_v = v1 - v0 starts at -v0 (approach); after separation it is +e v0
    assert rel_v[-1] / v0 == pytest.approx(e, rel=0.02)


def test_restitution_at_production_time_step():
    """At the default dt (sim.dt_fraction of conf/sim/default.yaml, 0.1 t_c of the lightest pair) explicit time
    stepping of the strongly damped dashpot (zeta ~0.5) costs a few % of restitution (measured 0.284 for 0.30 at
    0.1): bound it at 8 %. Follows the configured default. One contact phase only: 0.307 at 0.15 t_c
    and 0.327 at 0.2 with this start, so the phase test below is the stricter check."""
    mat = SoilMaterial.for_sim(load_material_cfg("dirt"), {"particle": {"radius": R, "polydispersity": 0.0}})
    cm = mat.soil_soil
    dem = SoilDEM(1, 2, mat, BOX, gravity=(0.0, 0.0, 0.0))  # dt = material.stable_dt
    dem.soil_soil = make_contact_material(cm.k_normal, mat.restitution, cm.k_tangential_ratio, 0.0)
    _, rel_v = run_head_on(dem, 0.5, 100)
    assert rel_v[-1] / 0.5 == pytest.approx(mat.restitution, rel=0.08)


def test_restitution_over_contact_phases_at_production_time_step(restitution_over_contact_phases):
    """The explicit step resolves a damped contact in ~10 steps at 0.1 t_c, so one collision's restitution
    depends on where within a step the contact starts. Over 8 onset phases (gaps spread over one step of
    approach) at the default dt: measured 0.237 .. 0.327 for 0.30 at 0.1 t_c; 0.204 .. 0.359 at 0.15 and
    0.172 .. 0.386 at 0.2 (dev/dt_check.py). Bound: every phase within -25 % / +10 %."""
    mat = SoilMaterial.for_sim(load_material_cfg("dirt"), {"particle": {"radius": R, "polydispersity": 0.0}})
    rel = restitution_over_contact_phases(mat, R) / mat.restitution - 1.0
    assert rel.min() > -0.25 and rel.max() < 0.10, rel


def test_exact_restitution_relation():
    for e in (0.95, 0.7, 0.3, 0.15):
        assert restitution_of_damping_ratio(damping_ratio_for_restitution(e)) == pytest.approx(e, abs=1e-9)
    with pytest.raises(ValueError):
        damping_ratio_for_restitution(0.1)  # beyond what the clamped dashpot can dissipate
    # small damping: clamping does not matter, the textbook relation holds
    assert damping_ratio_for_restitution(0.99) == pytest.approx(damping_ratio_unclamped(0.99), rel=0.01)
    # strong damping: the clamped law needs more damping than the textbook relation says
    assert damping_ratio_for_restitution(0.2) > 1.3 * damping_ratio_unclamped(0.2)


# --------------------------------------------------------------------------------------------------
def incline_system(mat, theta, friction, rolling_friction, lock_rotation, dt=2e-4):
    """One sphere resting on the bed bottom; the incline is gravity tilted by theta about y."""
    gravity = (G * math.sin(theta), 0.0, -G * math.cos(theta))
    dem = SoilDEM(1, 1, mat, BOX, dt=dt, gravity=gravity)
    dem.soil_ground = make_contact_material(mat.k_normal, 0.3, 2 / 7, friction, rolling_friction)
    m = mat.mass_of(R)
    z_eq = -5.0 + R - m * G * math.cos(theta) / mat.k_normal
    dem.set_state(np.array([[0.0, 0.0, z_eq]]))
    if lock_rotation:
        dem.inv_inertia.zero_()  # a non-rotating "block"
    return dem


def x_and_vx(dem, seconds):
    dem.simulate(int(round(seconds / dem.dt)))
    return float(dem.pos.numpy()[0, 0]), float(dem.vel.numpy()[0, 0])


@pytest.mark.parametrize("margin", [-0.05, 0.1])
def test_block_on_incline_sticks_below_and_slides_above_friction_angle(margin):
    mat = dirt()
    mu = 0.5
    theta = math.atan(mu) + margin
    dem = incline_system(mat, theta, mu, 0.0, lock_rotation=True)
    x0, v0 = x_and_vx(dem, 0.5)
    x1, v1 = x_and_vx(dem, 0.3)
    if margin < 0:
        # static friction: the tangential spring takes m g sin(theta) at an elastic offset, then no creep
        k_t = dem.soil_ground.k_tangential_ratio * dem.soil_ground.k_normal
        x_elastic = mat.mass_of(R) * G * math.sin(theta) / k_t
        assert abs(x1) < 2.0 * x_elastic
        assert abs(x1 - x0) < 1e-6 and abs(v1) < 1e-4
    else:
        a = (v1 - v0) / 0.3
        assert a == pytest.approx(G * (math.sin(theta) - mu * math.cos(theta)), rel=0.02)


def test_sphere_rolls_without_slipping_at_five_sevenths_g_sin():
    mat = dirt()
    theta = 0.3
    dem = incline_system(mat, theta, friction=0.8, rolling_friction=0.0, lock_rotation=False)
    _, v0 = x_and_vx(dem, 0.5)
    _, v1 = x_and_vx(dem, 0.3)
    assert (v1 - v0) / 0.3 == pytest.approx(5.0 / 7.0 * G * math.sin(theta), rel=0.02)
    # rolling, not sliding: contact point velocity v - omega_y r ~ 0
    w = dem.omega.numpy()[0]
    assert abs(v1 - w[1] * R) < 0.01 * abs(v1)


@pytest.mark.parametrize("tan_theta", [0.15, 0.3])
def test_rolling_resistance_threshold(tan_theta):
    mat = dirt()
    mu_r = 0.2
    theta = math.atan(tan_theta)
    dem = incline_system(mat, theta, friction=0.8, rolling_friction=mu_r, lock_rotation=False)
    x0, v0 = x_and_vx(dem, 0.5)
    x1, v1 = x_and_vx(dem, 0.3)
    if tan_theta < mu_r:
        # held by the rolling spring (elastic offset ~1 mm), no creep
        assert abs(x1) < 5e-3
        assert abs(x1 - x0) < 1e-6 and abs(v1) < 1e-4
    else:
        a = (v1 - v0) / 0.3
        assert a == pytest.approx(5.0 / 7.0 * G * (math.sin(theta) - mu_r * math.cos(theta)), rel=0.03)


# --------------------------------------------------------------------------------------------------
def test_material_mapping_dirt_and_sand():
    d = SoilMaterial.from_cfg(load_material_cfg("dirt"), 0.08, 0.1, 0.1, "explicit")
    s = SoilMaterial.from_cfg(load_material_cfg("sand"), 0.08, 0.1, 0.1, "explicit")
    assert d.bulk_cohesion_pa == 2100.0 and s.bulk_cohesion_pa == 0.0
    assert d.particle_density == pytest.approx(1474.0 / d.solid_fraction)
    assert s.cohesion_force == 0.0 and d.cohesion_force > 0.0
    # Rumpf: the cohesion force, spread over a packing, gives back the bulk cohesion (times the calibration
    # knob cohesion_scale, CALIBRATION.md)
    sigma_t = d.solid_fraction * d.coordination_number * d.cohesion_force / (math.pi * 0.16**2)
    assert sigma_t * math.tan(0.70) == pytest.approx(2100.0 * d.cohesion_scale, rel=1e-6)
    # stiffness scales with E / solid fraction: sand has 4.5x dirt's modulus
    assert s.k_normal / d.k_normal == pytest.approx(4.5 * d.solid_fraction / s.solid_fraction, rel=1e-6)
    # dt is dt_fraction of the lightest pair's contact time
    m_eff = 0.5 * d.mass_of(0.08 * 0.9)
    assert d.stable_dt == pytest.approx(0.1 * math.pi * math.sqrt(m_eff / d.k_normal), rel=1e-6)
    # overlap of a particle under one particle weight + cohesion stays far below 1 % of the radius
    assert (d.mass_of(0.08) * G + d.cohesion_force) / d.k_normal < 0.01 * 0.08
    # body contact: soil stiffness, the body's friction
    cm = d.contact_with(0.4)
    assert cm.friction == pytest.approx(0.4) and cm.k_normal == pytest.approx(d.k_normal)


def test_bad_material_values_raise_config_error_naming_the_key():
    cfg = load_material_cfg("dirt")
    cfg.particle.friction = -1
    with pytest.raises(ConfigError, match=r"material\.particle\.friction: must be >= 0, got -1"):
        SoilMaterial.for_sim(cfg, {"particle": {"radius": 0.08, "polydispersity": 0.0}})
    cfg = load_material_cfg("sand")
    del cfg.macro["youngs_modulus_pa"]
    with pytest.raises(ConfigError, match=r"material\.macro\.youngs_modulus_pa: missing"):
        SoilMaterial.for_sim(cfg, {"particle": {"radius": 0.08, "polydispersity": 0.0}})
    with pytest.raises(ConfigError, match="sim.particle.radius"):
        SoilMaterial.for_sim(load_material_cfg("dirt"), {"particle": {"radius": 0.0, "polydispersity": 0.0}})


@pytest.mark.parametrize("key,value,why", [("steel_friction", -0.1, "must be >= 0"),
                                           ("rock_friction", "rough", "must be a number"),
                                           ("steel_friction", None, "missing")])
def test_bad_interface_friction_is_a_one_line_config_error_naming_the_field(key, value, why):
    cfg = load_material_cfg("dirt")
    cfg.interface[key] = value
    with pytest.raises(ConfigError, match=rf"^material\.interface\.{key}: {why}") as err:
        SoilMaterial.for_sim(cfg, {"particle": {"radius": 0.08, "polydispersity": 0.0}})
    assert "\n" not in str(err.value)
    del cfg["interface"]
    with pytest.raises(ConfigError, match=r"^material\.interface: missing section"):
        SoilMaterial.for_sim(cfg, {"particle": {"radius": 0.08, "polydispersity": 0.0}})


@pytest.mark.parametrize("name", ["dirt", "sand", "gravel"])
def test_interface_friction_is_the_presets_and_no_part_of_its_beds(name):
    """Each preset's soil-steel and rock-soil mu (conf/material/<name>.yaml `interface`) reach its SoilMaterial; they
    are not in the bed caches' fingerprint (beds are soil alone)."""
    cfg = load_material_cfg(name)
    sim = {"particle": {"radius": 0.08, "polydispersity": 0.1}}
    m = SoilMaterial.for_sim(cfg, sim)
    assert (m.steel_friction, m.rock_friction) == (0.45, 0.60)  # the values of the former global sim.contact keys
    cfg.interface.steel_friction, cfg.interface.rock_friction = 0.3, 0.7
    other = SoilMaterial.for_sim(cfg, sim)
    assert (other.steel_friction, other.rock_friction) == (0.3, 0.7)
    assert other.fingerprint() == m.fingerprint()
