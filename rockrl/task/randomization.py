"""Per-episode randomisation (paper table "Randomized parameters", appendix A) as pure torch functions.

All samplers take an explicit ``torch.Generator`` so seeded runs repeat exactly.

Beyond the paper (off by default, ``randomization.contact.enabled``): domain randomisation of the contact
parameters. Per episode and per env, four multipliers ~ U(low, high) scale the soil-soil Coulomb friction and
cohesion force of the configured material, its rock-soil Coulomb friction (material.interface.rock_friction) and the
rock-steel (bucket) one (sim.contact.rock_steel_friction) (:data:`CONTACT_SCALE_NAMES`; the Warp kernels read them by
env, rockrl.sim.contact.scaled_material). The bed bottom and side walls (boundaries of the box, not the soil),
soil-steel friction (material.interface.steel_friction) and the rock-ground contact keep their values. Settled beds
come from the bank built with the nominal material.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from rockrl.util.errors import require, require_range


ROCK_DENSITY_MIN = 1000.0  # kg/m^3, a floor against a far tail of the density normal (never hit at 85 std)
CONTACT_SCALE_NAMES = ("soil_friction", "soil_cohesion", "rock_soil_friction", "rock_steel_friction")


@dataclass(frozen=True)
class ContactRandomization:
    """Ranges (low, high) of the per-env contact multipliers (-), in :data:`CONTACT_SCALE_NAMES` order."""

    enabled: bool
    ranges: tuple

    @classmethod
    def from_cfg(cls, c) -> "ContactRandomization":
        # friction and cohesion must stay physical (>= 0) for every sample
        ranges = tuple(require_range(c[name], f"randomization.contact.{name}", minimum=0.0)
                       for name in CONTACT_SCALE_NAMES)
        return cls(enabled=bool(c["enabled"]), ranges=ranges)


def sample_contact_scales(n: int, p: ContactRandomization, gen: torch.Generator, device) -> torch.Tensor:
    """Per-env multipliers [n, 4], column k ~ U(ranges[k]) (CONTACT_SCALE_NAMES order)."""
    lo = torch.tensor([r[0] for r in p.ranges], device=device)
    hi = torch.tensor([r[1] for r in p.ranges], device=device)
    return lo + (hi - lo) * torch.rand(n, len(CONTACT_SCALE_NAMES), generator=gen, device=device)


@dataclass(frozen=True)
class RandomizationParams:
    """The per-episode randomisation (``randomization``; the values are in conf/randomization/*.yaml)."""

    goal_mean: tuple  # m, (x, z) base frame
    goal_std: float  # m
    goal_disc_radius: float  # m
    rock_density_mean: float  # kg/m^3
    rock_density_std: float  # kg/m^3
    rock_x_range: tuple  # m, (low, high)
    rock_y: float  # m
    drop_height: float  # m
    geometry: str  # uniform: rock geometry ~ U{rocks}
    random_yaw: bool  # false = the paper: rocks enter in their mesh orientation
    contact: ContactRandomization  # enabled false = the paper's fixed material

    @classmethod
    def from_cfg(cls, r) -> "RandomizationParams":
        """``randomization`` -> params; ConfigError naming the first bad key (rockrl.config.validate calls it)."""
        gm = r["goal_mean"]
        require(gm is not None and len(gm) == 2, "randomization.goal_mean", "must be [x, z]", gm)
        p = cls(
            goal_mean=(float(gm[0]), float(gm[1])),
            goal_std=float(r["goal_std"]),
            goal_disc_radius=float(r["goal_disc_radius"]),
            rock_density_mean=float(r["rock_density_mean"]),
            rock_density_std=float(r["rock_density_std"]),
            rock_x_range=require_range(r["rock_x_range"], "randomization.rock_x_range"),
            rock_y=float(r["rock_y"]),
            drop_height=float(r["drop_height"]),
            geometry=str(r["geometry"]),
            random_yaw=bool(r["random_yaw"]),
            contact=ContactRandomization.from_cfg(r["contact"]),
        )
        require(p.goal_std >= 0, "randomization.goal_std", "must be >= 0", p.goal_std)
        require(p.goal_disc_radius >= 0, "randomization.goal_disc_radius", "must be >= 0", p.goal_disc_radius)
        require(p.rock_density_mean > 0, "randomization.rock_density_mean", "must be > 0", p.rock_density_mean)
        require(p.rock_density_std >= 0, "randomization.rock_density_std", "must be >= 0", p.rock_density_std)
        require(p.drop_height >= 0, "randomization.drop_height", "must be >= 0 m", p.drop_height)
        require(p.geometry == "uniform", "randomization.geometry", "must be uniform", p.geometry)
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
    density = density.clamp_min(ROCK_DENSITY_MIN)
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
