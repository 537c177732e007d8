"""Soil bed generation (fill + settle) and the bank of pre-settled beds used by masked resets.

A bed is filled with ``particles_per_env(material, bed)`` particles: the bulk volume of the bed times the
material's solid fraction over the mean particle volume. Generation: a loose lattice (spacing 1.1 x the
largest diameter, alternate layers shifted by half a spacing, small jitter, radii uniform in
r (1 +- polydispersity)) holding ~25 % more particles than needed rains down under gravity with an extra
viscous drag and nearly frictionless grains (settling aids, see RAIN_FRICTION); the lowest ``P`` particles of each bed are kept (so every bed in a bank has
the same ``P`` and its surface lies near ``surface_z`` when the packing reaches the solid fraction), then
the bed settles at the true parameters, without drag, until the mean speed is below
``REST_SPEED`` (or a time cap). All beds of a bank settle at once as the envs of one :class:`SoilDEM`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import warp as wp

from rockrl.util.errors import AssetError, require
from rockrl.sim.contact import make_contact_material
from rockrl.sim.dem import SoilDEM

BED_VERSION = 1  # bump when generation changes: invalidates caches
REST_SPEED = 5e-3  # m/s, mean particle speed below which a bed counts as settled
SETTLING_DRAG = 3.0  # 1/s, viscous drag of the rain phase (terminal speed g / drag ~ 3 m/s)
OVERFILL = 1.25  # lattice holds this many times the kept particles
# The rain phase uses nearly frictionless, cohesionless grains so the packing compacts to the dense
# random packing of an in-situ (compacted) soil (~0.6) instead of the loose ~0.45 that sticky grains
# rained in place would keep; the true parameters are switched on for the final settling.
RAIN_FRICTION = 0.1


def mean_particle_volume(radius: float, polydispersity: float) -> float:
    """E[4/3 pi r^3] for r uniform in radius*(1 +- p) (m^3)."""
    p = polydispersity
    if p <= 0:
        return 4.0 / 3.0 * math.pi * radius**3
    mean_r3 = radius**3 * ((1 + p) ** 4 - (1 - p) ** 4) / (8 * p)
    return 4.0 / 3.0 * math.pi * mean_r3


def particles_per_env(material, bed_cfg) -> int:
    """Particles per bed: bulk volume x solid fraction / mean particle volume."""
    volume = ((float(bed_cfg["x_max"]) - float(bed_cfg["x_min"])) * 2.0 * float(bed_cfg["y_half_width"])
              * float(bed_cfg["depth"]))
    v_p = mean_particle_volume(material.particle_radius, material.polydispersity)
    return int(round(volume * material.solid_fraction / v_p))


def _lattice(material, bed_cfg, count: int, rng: np.random.Generator):
    """Loose overlap-free lattice of ``count`` particles above the bed bottom; returns (pos, radius)."""
    r_max = material.max_radius
    a = 2.2 * r_max  # spacing; jitter +-0.04 a keeps gaps >= 2 r_max
    x0, x1 = float(bed_cfg["x_min"]) + r_max, float(bed_cfg["x_max"]) - r_max
    yh = float(bed_cfg["y_half_width"]) - r_max
    z0 = float(bed_cfg["surface_z"]) - float(bed_cfg["depth"]) + r_max * 1.05
    pts = []
    layer = 0
    while len(pts) < count:
        off = 0.5 * a * (layer % 2)
        xs = np.arange(x0 + off, x1 + 1e-9, a)
        ys = np.arange(-yh + off, yh + 1e-9, a)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        z = z0 + layer * a
        pts.extend(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1).tolist())
        layer += 1
    pos = np.asarray(pts[:count], dtype=np.float64)
    pos += rng.uniform(-0.04 * a, 0.04 * a, size=pos.shape)
    radius = material.particle_radius * (1.0 + rng.uniform(-material.polydispersity, material.polydispersity,
                                                            size=count))
    return pos, radius


def _spread_bits_3d(v: np.ndarray) -> np.ndarray:
    """The low 10 bits of each int spread to every third bit (the Morton interleave of one axis)."""
    v = v.astype(np.uint64) & np.uint64(0x3FF)
    for shift, mask in ((16, 0x030000FF), (8, 0x0300F00F), (4, 0x030C30C3), (2, 0x09249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def spatial_order(pos: np.ndarray, cell: float) -> np.ndarray:
    """Permutation that puts particles in Morton (Z-curve) order of cells of edge ``cell`` (m).

    The soil kernels run one thread per particle and gather each neighbour's state by index, so the order of the
    particles in memory is their memory locality: in Z order the grains of one GPU warp are neighbours of each
    other and read the same cache lines (a settled production bed: ~19 distinct 128-byte lines of positions per
    warp of 32, against ~150 in the height order the bed is generated in). Positions beyond 1024 cells per axis
    share the last cell (order only, never physics)."""
    pos = np.asarray(pos, np.float64).reshape(-1, 3)
    q = np.clip(np.floor((pos - pos.min(axis=0)) / float(cell)), 0, 1023).astype(np.int64)
    code = _spread_bits_3d(q[:, 0]) | (_spread_bits_3d(q[:, 1]) << np.uint64(1)) | (_spread_bits_3d(q[:, 2]) << np.uint64(2))
    return np.lexsort((pos[:, 0], pos[:, 1], pos[:, 2], code))  # ties within a cell: by position, not input order


def _settle(dem: SoilDEM, duration: float, max_duration: float, chunk: float = 0.1) -> float:
    """Run until the mean speed < REST_SPEED after ``duration`` s (cap ``max_duration``); returns time."""
    steps_chunk = max(1, int(round(chunk / dem.dt)))
    t = 0.0
    while True:
        dem.simulate(steps_chunk)
        t += steps_chunk * dem.dt
        if t >= duration:
            speed = np.linalg.norm(dem.vel.numpy(), axis=1).mean()
            if speed < REST_SPEED or t >= max_duration:
                return t


def generate_beds(material, sim_cfg, seeds, device: str = "cpu") -> dict:
    """Fill and settle one bed per seed; returns numpy arrays (K, P, ...) and generation stats."""
    bed_cfg = sim_cfg["bed"]
    settle_time = float(sim_cfg["bed_bank"]["settle_time"])
    require(settle_time > 0, "sim.bed_bank.settle_time", "must be > 0", settle_time)
    k = len(seeds)
    p_keep = particles_per_env(material, bed_cfg)
    p_fill = int(math.ceil(OVERFILL * p_keep))
    pos = np.zeros((k, p_fill, 3))
    rad = np.zeros((k, p_fill))
    for b, seed in enumerate(seeds):
        pos[b], rad[b] = _lattice(material, bed_cfg, p_fill, np.random.default_rng(int(seed)))

    # rain with drag
    rain = SoilDEM(k, p_fill, material, bed_cfg, sim_cfg, device=device, allow_sleep=False)
    rain.set_state(pos.reshape(-1, 3), radius=rad.reshape(-1))
    rain.drag = SETTLING_DRAG
    rain.soil_soil = make_contact_material(material.k_normal, material.restitution,
                                           material.tangential_stiffness_ratio, RAIN_FRICTION)
    _settle(rain, 0.6 * settle_time, 0.6 * settle_time)
    st = rain.state_numpy()

    # keep the lowest P of each bed (by the top of the sphere), settle at true parameters
    keep = np.argsort(st["pos"][:, :, 2] + st["radius"], axis=1)[:, :p_keep]
    take = lambda a: np.take_along_axis(a, keep[..., None] if a.ndim == 3 else keep, axis=1)  # noqa: E731
    dem = SoilDEM(k, p_keep, material, bed_cfg, sim_cfg, device=device, allow_sleep=False)
    dem.set_state(take(st["pos"]), take(st["vel"]), take(st["omega"]), take(st["radius"]))
    t_final = _settle(dem, 0.4 * settle_time, 3.0 * settle_time)
    st = dem.state_numpy()
    health = dem.health().numpy()
    top = st["pos"][:, :, 2] + st["radius"]
    return {
        "pos": st["pos"], "vel": st["vel"], "omega": st["omega"], "radius": st["radius"],
        "stats": {
            "particles_per_env": p_keep,
            "mean_speed": float(np.linalg.norm(st["vel"], axis=2).mean()),
            "max_overlap": float(dem.max_overlap().max()),
            "surface_z_mean_top10pct": float(np.mean(np.sort(top, axis=1)[:, -max(1, p_keep // 10):])),
            "final_settle_time": t_final,
            "health": health.tolist(),
            "dt": dem.dt,
        },
    }


class BedBank:
    """K settled beds with the same particle count P: numpy (K, P, ...) and flat Warp copies (K*P)."""

    def __init__(self, pos, vel, omega, radius, meta: dict | None = None, device: str = "cpu"):
        pos = np.asarray(pos, np.float32)
        require(pos.ndim == 3 and pos.shape[2] == 3, "bed_bank.pos", "must have shape (K, P, 3)", pos.shape)
        self.size, self.particles_per_env = int(pos.shape[0]), int(pos.shape[1])
        self.pos = pos
        self.vel = np.asarray(vel, np.float32).reshape(pos.shape)
        self.omega = np.asarray(omega, np.float32).reshape(pos.shape)
        self.radius = np.asarray(radius, np.float32).reshape(pos.shape[:2])
        # each bed's particles in Z order (spatial_order; the physics does not depend on the order)
        cell = 2.0 * float(self.radius.mean())
        order = np.stack([spatial_order(p, cell) for p in self.pos])
        for name in ("pos", "vel", "omega"):
            setattr(self, name, np.take_along_axis(getattr(self, name), order[..., None], axis=1))
        self.radius = np.take_along_axis(self.radius, order, axis=1)
        self.meta = dict(meta or {})
        self.device = device
        self.pos_wp = wp.array(self.pos.reshape(-1, 3), dtype=wp.vec3, device=device)
        self.vel_wp = wp.array(self.vel.reshape(-1, 3), dtype=wp.vec3, device=device)
        self.omega_wp = wp.array(self.omega.reshape(-1, 3), dtype=wp.vec3, device=device)
        self.radius_wp = wp.array(self.radius.reshape(-1), dtype=float, device=device)

    # ------------------------------------------------------------------------------------------
    def save(self, path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")  # per process: parallel test workers may build one bed
        np.savez_compressed(tmp, pos=self.pos, vel=self.vel, omega=self.omega, radius=self.radius,
                            meta=np.array(json.dumps(self.meta)))
        tmp.replace(path)

    @classmethod
    def load(cls, path, device: str = "cpu") -> "BedBank":
        path = Path(path)
        try:
            with np.load(path) as f:
                return cls(f["pos"], f["vel"], f["omega"], f["radius"], json.loads(str(f["meta"])), device)
        except (OSError, KeyError, ValueError) as exc:
            raise AssetError(f"{path}: not a readable bed bank ({exc})") from None

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def cache_key(material, sim_cfg, seeds) -> str:
        nb = sim_cfg["neighbor"]
        ident = {
            "version": BED_VERSION,
            "material": material.fingerprint(),
            "bed": {k: float(sim_cfg["bed"][k]) for k in ("x_min", "x_max", "y_half_width", "depth", "surface_z")},
            "settle_time": float(sim_cfg["bed_bank"]["settle_time"]),
            # rebuild_interval: a key of an older list schedule, at the value every bed was made with, so that their
            # cache files keep their names
            "neighbor": {**{k: str(nb[k]) for k in ("skin", "max_neighbors", "max_speed")}, "rebuild_interval": "None"},
            "seeds": [int(s) for s in seeds],
        }
        if float(sim_cfg["gravity"]) != 9.81:  # the beds are made under it; the standard value keeps the old names
            ident["gravity"] = float(sim_cfg["gravity"])
        return hashlib.sha1(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def build(cls, material, sim_cfg, device: str = "cpu", seeds=None) -> "BedBank":
        size = int(sim_cfg["bed_bank"]["size"])
        require(size >= 1, "sim.bed_bank.size", "must be >= 1", size)
        seeds = list(range(size)) if seeds is None else list(seeds)
        out = generate_beds(material, sim_cfg, seeds, device)
        meta = dict(out["stats"], seeds=seeds, material=material.name,
                    key=cls.cache_key(material, sim_cfg, seeds))
        return cls(out["pos"], out["vel"], out["omega"], out["radius"], meta, device)

    @classmethod
    def get_or_build(cls, material, sim_cfg, device: str = "cpu", seeds=None, cache_dir=None) -> "BedBank":
        """Load the cached bank for these parameters, or build and cache it (``sim.bed_bank.cache_dir``)."""
        bank_cfg = sim_cfg["bed_bank"]
        seeds = list(range(int(bank_cfg["size"]))) if seeds is None else list(seeds)
        cache_dir = Path(cache_dir or bank_cfg["cache_dir"])
        path = cache_dir / f"bed_{material.name}_{cls.cache_key(material, sim_cfg, seeds)}.npz"
        if path.exists():
            return cls.load(path, device)
        bank = cls.build(material, sim_cfg, device, seeds)
        bank.save(path)
        return bank
