"""The opt-in linearly implicit dashpots (sim.contact_damping: implicit): default bitwise unchanged,
binary restitution kept at a large time step, a settled bed at rest at the candidate time step."""

import hashlib
import math

import numpy as np
import pytest
from omegaconf import OmegaConf

from rockrl.config import CONF_DIR
from rockrl.util.errors import ConfigError
from rockrl.sim.bed import BedBank
from rockrl.sim.contact import implicit_damping_ratio_host
from rockrl.sim.dem import SoilDEM
from rockrl.sim.materials import SoilMaterial, load_material_cfg

BOX = dict(x_min=-5.0, x_max=5.0, y_half_width=5.0, depth=5.0, surface_z=0.0)  # bottom at z = -5
CANDIDATE_DT_FRACTION = 0.2  # the time step the option is meant to allow (dirt: 14 instead of 28 substeps)


def _column_hash(contact_damping=None):
    """12 polydisperse dirt spheres (friction, rolling, cohesion, walls) from a random start, 400 substeps."""
    sim = {"particle": {"radius": 0.08, "polydispersity": 0.1}, "dt_fraction": 0.1}  # contact_damping: None = shipped
    mat = SoilMaterial.for_sim(load_material_cfg("dirt"), sim if contact_damping is None else
                               {**sim, "contact_damping": contact_damping})
    n = 12
    rng = np.random.default_rng(3)
    r = 0.08 * (1 + 0.1 * rng.uniform(-1, 1, n))
    z = -5.0 + np.cumsum(2 * r) - r
    pos = np.stack([0.02 * rng.standard_normal(n), 0.02 * rng.standard_normal(n), z], 1)
    dem = SoilDEM(1, n, mat, BOX, {"neighbor": {"max_speed": 2.0}})
    dem.set_state(pos, 0.05 * rng.standard_normal((n, 3)), radius=r)
    dem.simulate(400)
    st = dem.state_numpy()
    return hashlib.sha1(b"".join(np.ascontiguousarray(st[k]).tobytes() for k in ("pos", "vel", "omega"))).hexdigest()


def test_default_is_explicit_and_bitwise_unchanged():
    """The reference hash was produced by the code before the option existed (commit 0e7aa01, CPU backend)."""
    assert OmegaConf.load(f"{CONF_DIR}/sim/default.yaml").contact_damping == "explicit"
    ref = "2ac13cfda19b1b93c2104389bebfd9921c329fb3"
    assert _column_hash() == ref
    assert _column_hash("explicit") == ref
    assert _column_hash("implicit") != ref  # the option does act
    # the bed caches of the default keep their pre-option fingerprints
    a = SoilMaterial.from_cfg(load_material_cfg("dirt"), 0.08, 0.1, 0.1, "explicit")
    b = SoilMaterial.from_cfg(load_material_cfg("dirt"), 0.08, 0.1, 0.1, "implicit")
    assert a.fingerprint() != b.fingerprint()
    with pytest.raises(ConfigError):
        SoilMaterial.from_cfg(load_material_cfg("dirt"), 0.08, 0.1, 0.1, "implicite")


def test_implicit_damping_ratio_solves_its_relation():
    for zeta in (0.1, 0.26, 0.5, 0.8):
        for w in (0.0, 0.3, 0.63, 1.0):
            for beta in (1.0, 2.0):
                z = implicit_damping_ratio_host(zeta, w, beta)
                assert z / math.sqrt(1.0 + beta * z * w) == pytest.approx(zeta, rel=1e-12)
                assert z >= zeta


@pytest.mark.parametrize("name", ["dirt", "sand"])
def test_implicit_restitution_over_contact_phases_at_large_time_step(name, restitution_over_contact_phases):
    """Binary head-on collision of two lightest spheres at dt = 0.2 t_c with the option on, 8 contact-onset
    phases. Measured (dev/dt_check.py): dirt 0.275 mean (0.193 .. 0.377) for 0.30, sand 0.484 (0.415 .. 0.574)
    for 0.50 -- the same accuracy as the explicit law at this dt (0.272, 0.481). Without the zeta' correction
    (zeta' = zeta) the implicit dashpot under-damps: dirt 0.316 (0.237 .. 0.414), caught by the phase bound.
    Bound: mean within -12 % / +8 %, every phase within -40 % / +30 %."""
    mat = SoilMaterial.from_cfg(load_material_cfg(name), 0.08, 0.1, CANDIDATE_DT_FRACTION, "implicit")
    rel = restitution_over_contact_phases(mat, mat.min_radius) / mat.restitution - 1.0
    assert -0.12 < rel.mean() < 0.08, rel
    assert rel.min() > -0.40 and rel.max() < 0.30, rel


def test_settled_bed_at_rest_at_candidate_time_step_with_implicit_damping(tmp_path):
    """The CI bed (dirt) settled and run at dt = 0.2 t_c with the option on comes to rest (the explicit law
    keeps a 0.045 m/s jitter there, docs/dt_study.md)."""
    cfg = OmegaConf.merge(OmegaConf.load(f"{CONF_DIR}/sim/default.yaml"), OmegaConf.load(f"{CONF_DIR}/sim/ci.yaml"))
    cfg.pop("defaults", None)
    cfg.bed_bank.cache_dir = str(tmp_path)
    cfg.bed_bank.size = 1
    cfg.dt_fraction = CANDIDATE_DT_FRACTION
    cfg.contact_damping = "implicit"
    mat = SoilMaterial.for_sim(load_material_cfg("dirt"), cfg)
    bank = BedBank.get_or_build(mat, cfg)
    dem = SoilDEM(bank.size, bank.particles_per_env, mat, cfg.bed, cfg)
    assert dem.implicit_damping == 1
    dem.set_state(bank.pos, bank.vel, bank.omega, bank.radius)
    dem.simulate(int(0.1 / dem.dt))
    early = float(np.linalg.norm(dem.vel.numpy(), axis=1).mean())
    dem.simulate(int(0.5 / dem.dt))
    speed = np.linalg.norm(dem.state_numpy()["vel"], axis=2)
    # measured (mean grain speed at 0.1 s -> 0.6 s): implicit 5.1e-3 -> 1.3e-3 m/s, decaying; the explicit law
    # at this dt 4.4e-2 -> 4.7e-2 (a sustained jitter); explicit at 0.1 t_c 3.1e-3 -> 1.3e-4
    assert speed.mean() < 5e-3 and speed.mean() < 0.5 * early, (early, speed.mean())
    assert dem.max_overlap().max() <= 0.03 * mat.particle_radius
    assert list(dem.health().numpy()) == [0] * bank.size
