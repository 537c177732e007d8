"""Cutting test (rockrl.calibrate.blade_cut): the Fundamental Earthmoving Equation against closed forms and the wedge's
statics, the rig's helpers against exact geometry, and a small blade rig in dirt against the FEE."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from rockrl import calibrate as C
from rockrl.sim.materials import SoilMaterial, load_material_cfg
from rockrl.sim.warp_utils import init_warp

ROOT = Path(__file__).resolve().parents[1]
SIM = OmegaConf.load(ROOT / "conf" / "sim" / "default.yaml")


def material(name="dirt", radius=0.08):
    return SoilMaterial.from_cfg(load_material_cfg(name), radius, 0.1, 0.1, "explicit")


def test_fee_vertical_smooth_blade_is_rankine():
    """alpha = 90 deg, delta = 0: P = w (gamma d^2 K_p / 2 + 2 c d sqrt(K_p)), beta = 45 deg - phi/2."""
    phi, c, gamma, d, w = 0.6, 1000.0, 15000.0, 0.5, 2.0
    kp = math.tan(0.25 * math.pi + 0.5 * phi) ** 2  # 3.3941
    f = C.fee_blade_force(d, w, 0.5 * math.pi, phi, c, gamma, 0.0)
    assert f["horizontal_n"] == pytest.approx(w * (0.5 * gamma * d * d * kp + 2.0 * c * d * math.sqrt(kp)), rel=1e-9)
    assert f["horizontal_n"] == pytest.approx(17268.75, abs=0.01)
    assert f["beta_rad"] == pytest.approx(0.25 * math.pi - 0.5 * phi, abs=1e-6)
    assert f["vertical_n"] == pytest.approx(0.0, abs=1e-6)


def test_fee_vertical_rough_blade_is_coulomb_passive():
    """alpha = 90 deg, c = 0: Coulomb's passive force on a rough vertical wall, P = gamma d^2 K_p / 2 with
    K_p = cos^2 phi / (cos delta (1 - sqrt(sin(phi + delta) sin(phi) / cos delta))^2), H = P cos delta."""
    phi, delta, gamma, d = 0.70, 0.30, 14460.0, 0.8
    kp = math.cos(phi) ** 2 / (math.cos(delta) * (1.0 - math.sqrt(math.sin(phi + delta) * math.sin(phi)
                                                               / math.cos(delta))) ** 2)
    f = C.fee_blade_force(d, 1.0, 0.5 * math.pi, phi, 0.0, gamma, delta)
    assert f["total_n"] == pytest.approx(0.5 * gamma * d * d * kp, rel=1e-7)
    assert f["horizontal_n"] == pytest.approx(0.5 * gamma * d * d * kp * math.cos(delta), rel=1e-7)


def test_fee_balances_the_wedge():
    """At the FEE's beta, the wedge (weight, surcharge, cohesion and the reaction at phi on the failure plane, P at
    delta and adhesion on the blade) is in equilibrium, for a raked blade with every term present; and beta is the
    least force."""
    d, w, a, phi, c, gamma, delta, ca, q = 0.8, 1.5, math.radians(60.0), 0.70, 2100.0, 14460.0, 0.35, 500.0, 1200.0
    f = C.fee_blade_force(d, w, a, phi, c, gamma, delta, adhesion=ca, surcharge=q)
    b, p = f["beta_rad"], f["total_n"]
    top = d * (1.0 / math.tan(a) + 1.0 / math.tan(b))  # the wedge's top between the blade and the outcrop
    weight = 0.5 * gamma * d * top * w + q * top * w
    cohesion = c * d / math.sin(b) * w  # on the wedge, down the failure plane
    adhesion = ca * d / math.sin(a) * w  # on the wedge, down the blade
    fx = p * math.sin(a + delta) + adhesion * math.cos(a) - cohesion * math.cos(b)
    fz = p * math.cos(a + delta) - adhesion * math.sin(a) - cohesion * math.sin(b) - weight
    r = fx / math.sin(b + phi)  # the failure plane's reaction, at phi from its normal
    assert r > 0
    assert fz + r * math.cos(b + phi) == pytest.approx(0.0, abs=1e-6 * p)
    for db in (-0.01, 0.01):  # a neighbouring wedge needs more force
        b2 = b + db
        top2 = d * (1.0 / math.tan(a) + 1.0 / math.tan(b2))
        den = math.cos(a + delta) + math.sin(a + delta) / math.tan(b2 + phi)
        p2 = w * (gamma * d * top2 / 2 + c * d * (1 + 1 / math.tan(b2) / math.tan(b2 + phi))
                  + q * top2 + ca * d * (1 - 1 / math.tan(a) / math.tan(b2 + phi))) / den
        assert p2 > p
    # dirt at the rig's default: d 0.8 m, rake 60 deg, steel mu 0.45: 28.2 kN/m, beta 25.2 deg
    f = C.fee_blade_force(0.8, 1.0, math.radians(60.0), 0.70, 2100.0, 1474.0 * 9.81, math.atan(0.45))
    assert f["horizontal_n"] == pytest.approx(28217.0, abs=1.0)
    assert math.degrees(f["beta_rad"]) == pytest.approx(25.17, abs=0.01)


def test_material_variant_rebuilds_the_mapping():
    m = material("dirt")
    same = C.material_variant(m)
    for k, v in vars(m).items():
        assert getattr(same, k) == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k
    half = C.material_variant(m, radius=0.04, wall_friction=0.0)
    assert half.wall_friction == 0.0 and half.particle_radius == 0.04
    assert half.k_normal == pytest.approx(0.5 * m.k_normal, rel=1e-12)  # k_n ~ E r
    assert half.cohesion_force == pytest.approx(0.25 * m.cohesion_force, rel=1e-12)  # Rumpf: F ~ c d^2
    assert half.bulk_cohesion_pa == m.bulk_cohesion_pa and half.particle_density == m.particle_density
    assert half.stable_dt == pytest.approx(0.5 * m.stable_dt, rel=1e-12)


def test_equivalent_surface_of_a_lattice():
    """A simple cubic lattice of touching spheres, n layers on z = 0: its dividing surface is its top, 2 n r."""
    r, n = 0.1, 6
    g = np.arange(10) * 2 * r + r
    x, y, z = np.meshgrid(g, g, r + 2 * r * np.arange(n), indexing="ij")
    pos = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    zs = C.equivalent_surface(pos, np.full(len(pos), r), 4.0, 8 * r, 2 * r)
    assert zs == pytest.approx(2 * n * r, rel=1e-9)


def test_blade_in_dirt_against_the_fee():
    """Dirt at the default radius, width 0.48 m, cuts 2 and 3.5 diameters deep (one specimen each): the steady force
    grows with depth (the FEE's by x2.65; the measured 1.3-2.2 over seeds 0-3, the shallow cut's grain-scale share
    being larger), the deep cut's is within -40 %/+60 % of the FEE's (seeds 0-3: 0.83-1.19), the rounded tip carries
    part of it, and the face's mobilised friction is within the blade's mu (steel, 0.45)."""
    init_warp()
    cfg = OmegaConf.merge(OmegaConf.load(ROOT / "conf" / "calibrate.yaml").sizes.small.blade,
                          {"width": 0.48, "travel_depths": 1.6, "steady_from_depths": 0.9, "samples": 12})
    m = C.material_variant(material("dirt"), wall_friction=0.0)
    out = C.blade_run(m, SIM, cfg, [0.32, 0.56], "cpu", [0])
    assert out["healthy"]
    shallow, deep = out["depths"]
    assert 0 < 1.2 * shallow["horizontal_force_n_m"] < deep["horizontal_force_n_m"], (shallow, deep)
    assert deep["fee_horizontal_n_m"] > 2.0 * shallow["fee_horizontal_n_m"]
    assert 0.6 < deep["ratio"] < 1.6, deep
    for b in (shallow, deep):
        assert 0.0 < b["tip_horizontal_force_n_m"] < b["horizontal_force_n_m"], b
        assert 0.0 <= b["interface_friction_rad"] <= math.atan(0.45) + 0.01, b
