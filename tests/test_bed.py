"""Soil bed generation and the bed bank (ci fidelity: radius 0.14 m, ~560 particles)."""

from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from rockrl.util.errors import AssetError
from rockrl.sim.bed import BedBank, mean_particle_volume, particles_per_env, spatial_order
from rockrl.sim.dem import SoilDEM
from rockrl.sim.materials import SoilMaterial, load_material_cfg

CONF = Path(__file__).resolve().parents[1] / "conf"


def ci_sim_cfg(cache_dir):
    cfg = OmegaConf.merge(OmegaConf.load(CONF / "sim" / "default.yaml"), OmegaConf.load(CONF / "sim" / "ci.yaml"))
    cfg.pop("defaults", None)
    cfg.bed_bank.cache_dir = str(cache_dir)
    return cfg


def material_for(cfg, name="dirt"):
    return SoilMaterial.for_sim(load_material_cfg(name), cfg)


@pytest.fixture(scope="module")
def ci_bank(tmp_path_factory):
    cache = tmp_path_factory.mktemp("beds")
    cfg = ci_sim_cfg(cache)
    mat = material_for(cfg)
    bank = BedBank.get_or_build(mat, cfg)
    return bank, cfg, mat, cache


def test_particle_count_from_bulk_volume_and_solid_fraction():
    cfg = ci_sim_cfg("unused")
    mat = material_for(cfg)
    p = particles_per_env(mat, cfg.bed)
    volume = 8.5 * 3.2 * 0.4
    assert p == round(volume * mat.solid_fraction / mean_particle_volume(0.14, 0.1))
    # polydispersity raises the mean volume above the mean radius' volume
    assert mean_particle_volume(0.14, 0.1) > 4 / 3 * np.pi * 0.14**3


def test_settled_bed_is_at_rest_with_small_overlaps(ci_bank):
    bank, cfg, mat, _ = ci_bank
    assert bank.size == cfg.bed_bank.size and bank.particles_per_env == particles_per_env(mat, cfg.bed)
    dem = SoilDEM(bank.size, bank.particles_per_env, mat, cfg.bed, cfg)
    dem.set_state(bank.pos, bank.vel, bank.omega, bank.radius)
    dem.simulate(int(0.2 / dem.dt))  # stays at rest at true parameters
    st = dem.state_numpy()
    speed = np.linalg.norm(st["vel"], axis=2)
    assert speed.mean() < 1e-2
    assert dem.max_overlap().max() <= 0.02 * mat.particle_radius
    assert list(dem.health().numpy()) == [0] * bank.size
    # every particle in the bed box, below a bounded height, and the count kept
    pos = st["pos"]
    assert st["pos"].shape[1] == bank.particles_per_env
    assert pos[..., 0].min() >= cfg.bed.x_min and pos[..., 0].max() <= cfg.bed.x_max
    assert np.abs(pos[..., 1]).max() <= cfg.bed.y_half_width
    assert pos[..., 2].min() >= cfg.bed.surface_z - cfg.bed.depth
    # surface: the top 10 % of the particles reach the nominal surface within ~one diameter
    top = np.sort(pos[..., 2] + st["radius"], axis=1)[:, -bank.particles_per_env // 10:].mean()
    assert abs(top - cfg.bed.surface_z) < 2.0 * mat.particle_radius


def test_bank_cache_round_trip(ci_bank, tmp_path):
    bank, cfg, mat, cache = ci_bank
    files = list(Path(cache).glob("bed_dirt_*.npz"))
    assert len(files) == 1
    again = BedBank.get_or_build(mat, cfg)  # cache hit: same arrays
    assert np.array_equal(again.pos, bank.pos) and np.array_equal(again.radius, bank.radius)
    path = tmp_path / "bank.npz"
    bank.save(path)
    loaded = BedBank.load(path)
    for k in ("pos", "vel", "omega", "radius"):
        assert np.array_equal(getattr(loaded, k), getattr(bank, k))
    assert loaded.meta["particles_per_env"] == bank.particles_per_env
    # a parameter that changes the bed changes the key
    cfg2 = cfg.copy()
    cfg2.bed.depth = 0.5
    assert BedBank.cache_key(mat, cfg2, [0]) != BedBank.cache_key(mat, cfg, [0])


def test_bank_beds_are_in_z_order_same_particles(ci_bank):
    """A bank stores each bed's particles in Z order (memory locality of the neighbour gathers): the same
    particles (rows as a set) as given, and index neighbours are space neighbours (a shuffled bed is far worse)."""
    bank, cfg, mat, cache = ci_bank
    rng = np.random.default_rng(0)
    shuffle = rng.permutation(bank.particles_per_env)
    again = BedBank(bank.pos[:, shuffle], bank.vel[:, shuffle], bank.omega[:, shuffle], bank.radius[:, shuffle])
    for k in ("pos", "vel", "omega", "radius"):  # sorted back to the very same order (the key is the position)
        assert np.array_equal(getattr(again, k), getattr(bank, k))
    gap = lambda p: np.median(np.linalg.norm(np.diff(p, axis=0), axis=1))  # noqa: E731
    assert gap(bank.pos[0]) < 3.0 * mat.particle_radius < gap(bank.pos[0][shuffle])
    # Z order of a lattice of unit cells: every 8 consecutive points form one 2x2x2 block
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5
    g = g[rng.permutation(len(g))]
    blocks = g[spatial_order(g, 1.0)]
    for b in range(0, 64, 8):
        assert np.ptp(blocks[b:b + 8], axis=0).max() == 1.0


def test_broken_bank_file_raises_asset_error(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(AssetError, match="bad.npz"):
        BedBank.load(bad)
