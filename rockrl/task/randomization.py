"""Per-episode randomisation (paper table "Randomized parameters", appendix A) as pure torch functions.

All samplers take an explicit ``torch.Generator`` so seeded runs repeat exactly.

Beyond the paper (off by default, ``randomization.contact.enabled``): domain randomisation of the contact
parameters. Per episode and per env, four multipliers ~ U(low, high) scale the soil-soil Coulomb friction and
cohesion force and the rock-soil and rock-steel (bucket) Coulomb friction of the configured material
(:data:`CONTACT_SCALE_NAMES`; the Warp kernels read them by env, rockrl.sim.contact.scaled_material). The bed
bottom and side walls (boundaries of the box, not the soil), soil-steel friction and the rock-ground contact
keep their values. Settled beds come from the bank built with the nominal material.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from rockrl.util.errors import require


CONTACT_SCALE_NAMES = ("soil_friction", "soil_cohesion", "rock_soil_friction", "rock_steel_friction")


@dataclass(frozen=True)
class ContactRandomization:
    """Ranges (low, high) of the per-env contact multipliers (-), in :data:`CONTACT_SCALE_NAMES` order."""

    enabled: bool = False
    ranges: tuple = ((1.0, 1.0),) * len(CONTACT_SCALE_NAMES)

    @classmethod
    def from_cfg(cls, c) -> "ContactRandomization":
        if c is None:
            return cls()
        get = (lambda k, d=None: c.get(k, d)) if hasattr(c, "get") else (lambda k, d=None: getattr(c, k, d))
        ranges = []
        for name in CONTACT_SCALE_NAMES:
            r = get(name, [1.0, 1.0])
            key = f"randomization.contact.{name}"
            require(r is not None and len(r) == 2, key, "must be [low, high]", r)
            lo, hi = float(r[0]), float(r[1])
            # friction and cohesion must stay physical (>= 0) for every sample
            require(0.0 <= lo <= hi, key, "must be [low, high] with 0 <= low <= high", list(r))
            ranges.append((lo, hi))
        return cls(enabled=bool(get("enabled", False)), ranges=tuple(ranges))


def sample_contact_scales(n: int, p: ContactRandomization, gen: torch.Generator, device) -> torch.Tensor:
    """Per-env multipliers [n, 4], column k ~ U(ranges[k]) (CONTACT_SCALE_NAMES order)."""
    lo = torch.tensor([r[0] for r in p.ranges], device=device)
    hi = torch.tensor([r[1] for r in p.ranges], device=device)
    return lo + (hi - lo) * torch.rand(n, len(CONTACT_SCALE_NAMES), generator=gen, device=device)


@dataclass(frozen=True)
class RandomizationParams:
    goal_mean: tuple = (-7.0, 1.5)  # m, (x, z) base frame
    goal_std: float = 0.1  # m
    goal_disc_radius: float = 0.3  # m
    rock_density_mean: float = 2000.0  # kg/m^3
    rock_density_std: float = 85.0  # kg/m^3
    rock_density_min: float = 1000.0  # kg/m^3, guard against a far tail of the normal (never hit at 85 std)
    rock_x_range: tuple = (-11.5, -8.0)  # m
    rock_y: float = 0.0  # m
    drop_height: float = 0.5  # m
    random_yaw: bool = False  # paper: rocks enter in their mesh orientation
    contact: ContactRandomization = ContactRandomization()  # off: the paper's fixed material

    @classmethod
    def from_cfg(cls, r) -> "RandomizationParams":
        get = (lambda k, d=None: r.get(k, d)) if hasattr(r, "get") else (lambda k, d=None: getattr(r, k, d))
        gm = get("goal_mean")
        require(gm is not None and len(gm) == 2, "randomization.goal_mean", "must be [x, z]", gm)
        xr = get("rock_x_range")
        require(xr is not None and len(xr) == 2 and float(xr[0]) < float(xr[1]), "randomization.rock_x_range",
                "must be [low, high] with low < high", xr)
        p = cls(
            goal_mean=(float(gm[0]), float(gm[1])),
            goal_std=float(get("goal_std")),
            goal_disc_radius=float(get("goal_disc_radius")),
            rock_density_mean=float(get("rock_density_mean")),
            rock_density_std=float(get("rock_density_std")),
            rock_x_range=(float(xr[0]), float(xr[1])),
            rock_y=float(get("rock_y", 0.0)),
            drop_height=float(get("drop_height", 0.5)),
            random_yaw=bool(get("random_yaw", False)),
            contact=ContactRandomization.from_cfg(get("contact")),
        )
        require(p.goal_std >= 0, "randomization.goal_std", "must be >= 0", p.goal_std)
        require(p.goal_disc_radius > 0, "randomization.goal_disc_radius", "must be > 0", p.goal_disc_radius)
        require(p.rock_density_mean > 0, "randomization.rock_density_mean", "must be > 0", p.rock_density_mean)
        require(p.rock_density_std >= 0, "randomization.rock_density_std", "must be >= 0", p.rock_density_std)
        require(p.drop_height >= 0, "randomization.drop_height", "must be >= 0", p.drop_height)
        return p


def project_onto_disc(points: torch.Tensor, centre: torch.Tensor, radius: float) -> torch.Tensor:
    """Points outside the disc of ``radius`` around ``centre`` are moved radially onto its edge."""
    d = points - centre
    dist = d.norm(dim=-1, keepdim=True)
    scale = torch.where(dist > radius, radius / dist.clamp_min(1e-12), torch.ones_like(dist))
    return centre + d * scale


def sample_goal(n: int, p: RandomizationParams, gen: torch.Generator, device) -> torch.Tensor:
    """Goal (x, z) ~ N(goal_mean, goal_std^2 I), projected onto the disc of goal_disc_radius. Shape [n, 2]."""
    mean = torch.tensor(p.goal_mean, device=device)
    g = mean + p.goal_std * torch.randn(n, 2, generator=gen, device=device)
    return project_onto_disc(g, mean, p.goal_disc_radius)


def sample_rock(n: int, p: RandomizationParams, num_shapes: int, gen: torch.Generator, device):
    """Rock geometry index ~ U{0..G-1}, density ~ N(mean, std^2) (floored), x ~ U(range), y fixed, and the
    orientation quaternion (x, y, z, w): identity, or a uniform yaw if ``random_yaw``."""
    geometry = torch.randint(0, num_shapes, (n,), generator=gen, device=device, dtype=torch.int32)
    density = p.rock_density_mean + p.rock_density_std * torch.randn(n, generator=gen, device=device)
    density = density.clamp_min(p.rock_density_min)
    lo, hi = p.rock_x_range
    x = lo + (hi - lo) * torch.rand(n, generator=gen, device=device)
    xy = torch.stack([x, torch.full_like(x, p.rock_y)], dim=-1)
    quat = torch.zeros(n, 4, device=device)
    if p.random_yaw:
        yaw = 2.0 * math.pi * torch.rand(n, generator=gen, device=device)
        quat[:, 2] = torch.sin(0.5 * yaw)
        quat[:, 3] = torch.cos(0.5 * yaw)
    else:
        quat[:, 3] = 1.0
    return geometry, density, xy, quat


def initial_q_from_table(rock_x: torch.Tensor, band_lower_edges: torch.Tensor, band_q: torch.Tensor) -> torch.Tensor:
    """Appendix-A table lookup on device: row k applies for edges[k] <= x < edges[k-1] (edges descending).

    ``band_lower_edges`` [K-1] descending lower bounds (e.g. -8.0, -8.5, ..., -11.5), ``band_q`` [K, 3]; x at or
    above the first edge takes row 0, x below the last edge takes the last row.
    """
    # count the edges strictly above x: x >= -8.0 -> 0 rows passed; -8.5 <= x < -8.0 -> 1; ...
    idx = (rock_x.unsqueeze(-1) < band_lower_edges.unsqueeze(0)).sum(-1)
    return band_q[idx]
