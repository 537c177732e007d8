"""Soil materials: the paper's macroscopic tables mapped to DEM particle parameters (documented here).

Mapping (``SoilMaterial.from_cfg``), SI units throughout:

* particle density  rho_p = rho_bulk / phi, phi = ``particle.solid_fraction`` of the settled packing,
  so a bed packed at phi has the table's bulk density (checked by calibration, CALIBRATION.md).
* normal stiffness: linear, chosen so that the *packing* has the table's bulk Young's modulus. The
  affine (Voigt) micromechanical estimate for a random packing of spheres of radius R with linear contacts
  (normal k_n, tangential alpha k_n, solid fraction phi, coordination Z; Walton 1987, Cambou et al.) is
  E = phi Z k_n / (5 pi R) * (2 + 3 alpha) / (4 + alpha), hence
  k_n = s E * 5 pi R (4 + alpha) / (phi Z (2 + 3 alpha))   (~3.3 E d for phi 0.6, Z 6, alpha 2/7, s = 1),
  with s = ``particle.stiffness_scale`` (calibration knob, 1.0 = raw mapping): the estimate ignores the grains'
  non-affine rearrangement, and the oedometer of rockrl.calibrate measures the packing's E (CALIBRATION.md).
  k_n sets dt (t_c ~ 1 / sqrt(k_n)), so a scale s divides dt by sqrt(s) and multiplies the substeps per control
  step by about sqrt(s).
  A simple-cubic spring lattice (E = k/d) would be 3.3x softer than the table and let overlaps under the
  bed's self-weight reach ~5 % of the radius; with this mapping they stay <= ~2 %. Hertz with the grain
  modulus (quartz ~70 GPa) would be ~1e4 x stiffer (dt ~ 1e-6 s, unusable); Hertz with the bulk E makes
  the bed modulus depend on overlap (too soft near the free surface).
* cohesion force (Rumpf 1962): the tensile strength of a packing of bonded spheres is
  sigma_t = phi * Z * F / (pi d^2) (Z = ``particle.coordination_number``). Mohr-Coulomb with tension cut-off
  at sigma_t gives c = sigma_t * tan(phi_int), hence F = c * pi d^2 / (phi * Z * tan(phi_int)), times
  ``particle.cohesion_scale`` (calibration knob, 1.0 = raw mapping). Dirt: ~56 N at r = 0.08 m, about one
  particle weight (Bond number ~1, a moist cohesive soil); sand: 0.
* friction, rolling friction, restitution, wall/ground friction: particle-level values stored in the YAML
  (initial values, calibrated against the internal friction angle by the virtual shear test of rockrl.calibrate).
* interface friction (``interface:``): the Coulomb mu of a soil grain on the bucket's steel (``steel_friction``,
  mu = tan(delta), delta the soil-steel interface friction angle: Potyondy 1961) and of a rock clump sphere on a grain
  (``rock_friction``), per material; each preset documents its value and source. rockrl.sim.world builds the
  soil-bucket and soil-rock contacts from them (:meth:`SoilMaterial.contact_with`), the calibration blade rig its
  blade's. They are no part of a bed (beds are soil alone), so the bed caches' fingerprint leaves them out.
* damping ratio zeta from restitution e with the exact relation of the clamped dashpot
  (:func:`rockrl.sim.contact.damping_ratio_for_restitution`).
* stable time step dt = dt_fraction * t_c with t_c = pi sqrt(m_eff / k) for the lightest pair
  (two smallest particles, m_eff = m_min / 2, undamped: the shortest contact), divided by
  sqrt(3.5 k_t/k_n) when the tangential mode (effective mass 2/7 m_eff for spheres) is faster.

Macroscopic entries not mapped to particles (max density, dilatancy, swell factor, repose compaction
rate) are parameters of the paper's continuum soil model; they are carried for calibration/reference.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass

from rockrl.config import complete
from rockrl.util.errors import require
from rockrl.sim.contact import (
    CONTACT_DAMPING_MODES,
    MIN_RESTITUTION,
    ContactMaterial,
    contact_duration_host,
    contact_material_dict,
    make_contact_material,
)

_MACRO_KEYS = (
    "cohesion_pa",
    "density_kg_m3",
    "max_density_kg_m3",
    "youngs_modulus_pa",
    "internal_friction_rad",
    "dilatancy_rad",
    "swell_factor",
    "repose_compaction_rate",
)
_PARTICLE_KEYS = (
    "solid_fraction",
    "coordination_number",
    "friction",
    "rolling_friction",
    "restitution",
    "tangential_stiffness_ratio",
    "cohesion_scale",
    "stiffness_scale",
    "cohesion_gap_fraction",
    "ground_friction",
    "ground_cohesion_scale",
    "wall_friction",
    "crush_overlap_fraction",
)
INTERFACE_KEYS = ("steel_friction", "rock_friction")  # soil vs the bodies: bucket/blade steel, rock


def _get(cfg, key):
    if cfg is None:
        return None
    if hasattr(cfg, "get"):
        return cfg.get(key)
    return getattr(cfg, key, None)


def _num(section, name: str, key: str) -> float:
    val = _get(section, key)
    require(val is not None, f"material.{name}.{key}", "missing")
    try:
        return float(val)
    except (TypeError, ValueError):
        require(False, f"material.{name}.{key}", "must be a number", val)


@dataclass(frozen=True)
class SoilMaterial:
    """Particle-level soil parameters derived from a macroscopic table (see module docstring)."""

    name: str
    # macroscopic table (paper appendix A/B)
    bulk_cohesion_pa: float
    bulk_density: float  # kg/m^3
    max_density: float  # kg/m^3
    youngs_modulus: float  # Pa
    internal_friction_angle: float  # rad
    dilatancy_angle: float  # rad
    swell_factor: float
    repose_compaction_rate: float
    # particle level
    particle_radius: float  # m, mean
    polydispersity: float  # radii uniform in r (1 +- p)
    solid_fraction: float
    coordination_number: float
    friction: float
    rolling_friction: float
    restitution: float
    tangential_stiffness_ratio: float
    cohesion_scale: float
    stiffness_scale: float  # multiplier on the mapped k_n (1.0 = raw mapping)
    cohesion_gap: float  # m
    crush_overlap: float  # m, spring force stops growing beyond this overlap (rockrl.sim.contact)
    ground_friction: float
    ground_cohesion_scale: float
    wall_friction: float
    # soil vs the other bodies (``interface:``): Coulomb mu on the bucket's steel (tan of the interface friction
    # angle) and on a rock clump sphere. Not in the fingerprint: beds are soil alone
    steel_friction: float
    rock_friction: float
    dt_fraction: float
    # derived
    particle_density: float  # kg/m^3
    k_normal: float  # N/m
    cohesion_force: float  # N
    # "explicit" | "implicit": linearly implicit dashpots (rockrl.sim.contact; sim.contact_damping)
    contact_damping: str

    @classmethod
    def for_sim(cls, material_cfg, sim_cfg) -> "SoilMaterial":
        """The material at a simulation fidelity: ``from_cfg`` with the ``sim`` config's particle.radius,
        particle.polydispersity, dt_fraction and contact_damping (``sim_cfg`` whole or in part, merged onto the
        composed default: rockrl.config.complete)."""
        sim = complete(sim_cfg, "sim")
        return cls.from_cfg(material_cfg, float(sim.particle.radius), float(sim.particle.polydispersity),
                            float(sim.dt_fraction), str(sim.contact_damping))

    @classmethod
    def from_cfg(cls, material_cfg, particle_radius: float, polydispersity: float, dt_fraction: float,
                 contact_damping: str) -> "SoilMaterial":
        """Build from ``conf/material/<name>.yaml`` (``macro:``, ``interface:`` and ``particle:`` sections) at the
        fidelity the arguments name (``for_sim`` reads them from a ``sim`` config)."""
        require(material_cfg is not None, "material", "missing")
        name = str(_get(material_cfg, "name") or "soil")
        macro = _get(material_cfg, "macro")
        part = _get(material_cfg, "particle")
        interface = _get(material_cfg, "interface")
        require(macro is not None, "material.macro", "missing section")
        require(part is not None, "material.particle", "missing section")
        require(interface is not None, "material.interface",
                "missing section (steel_friction, rock_friction: see conf/material/dirt.yaml)")
        m = {k: _num(macro, "macro", k) for k in _MACRO_KEYS}
        p = {k: _num(part, "particle", k) for k in _PARTICLE_KEYS}
        f = {k: _num(interface, "interface", k) for k in INTERFACE_KEYS}
        r = float(particle_radius)
        require(r > 0.0, "sim.particle.radius", "must be > 0", particle_radius)
        require(0.0 <= polydispersity < 0.5, "sim.particle.polydispersity", "must be in [0, 0.5)",
                polydispersity)
        require(contact_damping in CONTACT_DAMPING_MODES, "sim.contact_damping",
                f"must be one of {CONTACT_DAMPING_MODES}", contact_damping)
        require(0.0 < dt_fraction <= 0.3, "sim.dt_fraction", "must be in (0, 0.3] for stability",
                dt_fraction)

        require(m["cohesion_pa"] >= 0, "material.macro.cohesion_pa", "must be >= 0", m["cohesion_pa"])
        require(m["density_kg_m3"] > 0, "material.macro.density_kg_m3", "must be > 0", m["density_kg_m3"])
        require(m["youngs_modulus_pa"] > 0, "material.macro.youngs_modulus_pa", "must be > 0",
                m["youngs_modulus_pa"])
        require(0.0 < m["internal_friction_rad"] < math.pi / 2, "material.macro.internal_friction_rad",
                "must be in (0, pi/2)", m["internal_friction_rad"])
        require(0.0 < p["solid_fraction"] < 0.75, "material.particle.solid_fraction",
                "must be in (0, 0.75) (random sphere packings: 0.55-0.64)", p["solid_fraction"])
        require(p["coordination_number"] > 0, "material.particle.coordination_number", "must be > 0",
                p["coordination_number"])
        for key in ("friction", "rolling_friction", "ground_friction", "wall_friction", "cohesion_scale",
                    "ground_cohesion_scale", "cohesion_gap_fraction"):
            require(p[key] >= 0.0, f"material.particle.{key}", "must be >= 0", p[key])
        for key in INTERFACE_KEYS:
            require(f[key] >= 0.0, f"material.interface.{key}", "must be >= 0", f[key])
        require(p["stiffness_scale"] > 0.0, "material.particle.stiffness_scale", "must be > 0", p["stiffness_scale"])
        require(p["rolling_friction"] <= 0.5, "material.particle.rolling_friction",
                "must be <= 0.5 (type-C spring stability)", p["rolling_friction"])
        require(p["cohesion_gap_fraction"] <= 0.2, "material.particle.cohesion_gap_fraction",
                "must be <= 0.2 (fraction of the radius)", p["cohesion_gap_fraction"])
        require(MIN_RESTITUTION <= p["restitution"] <= 1.0, "material.particle.restitution",
                f"must be in [{MIN_RESTITUTION}, 1] (range of the clamped dashpot)", p["restitution"])
        require(0.0 < p["tangential_stiffness_ratio"] <= 1.0, "material.particle.tangential_stiffness_ratio",
                "must be in (0, 1]", p["tangential_stiffness_ratio"])

        # overlap (fraction of the smallest radius) beyond which a grain yields instead of storing more elastic
        # energy; settled beds overlap ~2 %, so 0.3 never acts there
        crush_fraction = p["crush_overlap_fraction"]
        require(0.0 < crush_fraction <= 1.0, "material.particle.crush_overlap_fraction", "must be in (0, 1]",
                crush_fraction)
        phi = p["solid_fraction"]
        d = 2.0 * r
        particle_density = m["density_kg_m3"] / phi
        alpha = p["tangential_stiffness_ratio"]
        k_normal = (p["stiffness_scale"] * m["youngs_modulus_pa"] * 5.0 * math.pi * r * (4.0 + alpha)
                    / (phi * p["coordination_number"] * (2.0 + 3.0 * alpha)))
        tan_phi = math.tan(m["internal_friction_rad"])
        cohesion_force = (p["cohesion_scale"] * m["cohesion_pa"] * math.pi * d * d
                          / (phi * p["coordination_number"] * tan_phi))
        return cls(
            name=name,
            bulk_cohesion_pa=m["cohesion_pa"],
            bulk_density=m["density_kg_m3"],
            max_density=m["max_density_kg_m3"],
            youngs_modulus=m["youngs_modulus_pa"],
            internal_friction_angle=m["internal_friction_rad"],
            dilatancy_angle=m["dilatancy_rad"],
            swell_factor=m["swell_factor"],
            repose_compaction_rate=m["repose_compaction_rate"],
            particle_radius=r,
            polydispersity=float(polydispersity),
            solid_fraction=phi,
            coordination_number=p["coordination_number"],
            friction=p["friction"],
            rolling_friction=p["rolling_friction"],
            restitution=p["restitution"],
            tangential_stiffness_ratio=p["tangential_stiffness_ratio"],
            cohesion_scale=p["cohesion_scale"],
            stiffness_scale=p["stiffness_scale"],
            cohesion_gap=p["cohesion_gap_fraction"] * r,
            crush_overlap=crush_fraction * r * (1.0 - float(polydispersity)),
            ground_friction=p["ground_friction"],
            ground_cohesion_scale=p["ground_cohesion_scale"],
            wall_friction=p["wall_friction"],
            steel_friction=f["steel_friction"],
            rock_friction=f["rock_friction"],
            dt_fraction=float(dt_fraction),
            contact_damping=str(contact_damping),
            particle_density=particle_density,
            k_normal=k_normal,
            cohesion_force=cohesion_force,
        )

    # --- masses and time step -------------------------------------------------------------------
    def mass_of(self, radius: float) -> float:
        """Mass (kg) of a soil sphere of ``radius`` (m)."""
        return self.particle_density * 4.0 / 3.0 * math.pi * radius**3

    @property
    def min_radius(self) -> float:
        return self.particle_radius * (1.0 - self.polydispersity)

    @property
    def max_radius(self) -> float:
        return self.particle_radius * (1.0 + self.polydispersity)

    @property
    def contact_time(self) -> float:
        """Shortest binary contact time (s): two smallest particles, undamped."""
        m_eff = 0.5 * self.mass_of(self.min_radius)
        return contact_duration_host(self.k_normal, m_eff, 0.0)

    @property
    def stable_dt(self) -> float:
        """DEM time step (s) = dt_fraction * t_c, shortened if the tangential mode is faster."""
        tangential_speedup = max(1.0, math.sqrt(3.5 * self.tangential_stiffness_ratio))
        return self.dt_fraction * self.contact_time / tangential_speedup

    def substeps_per(self, control_dt: float) -> int:
        """DEM substeps per control step of ``control_dt`` (s) at this material's stable dt (sim.substeps: auto)."""
        return int(math.ceil(control_dt / self.stable_dt))

    # --- contact materials ----------------------------------------------------------------------
    def _contact(self, friction, restitution, rolling, cohesion_force, crush: bool = True) -> ContactMaterial:
        return make_contact_material(
            k_normal=self.k_normal,
            restitution=restitution,
            k_tangential_ratio=self.tangential_stiffness_ratio,
            friction=friction,
            rolling_friction=rolling,
            cohesion_force=cohesion_force,
            cohesion_gap=self.cohesion_gap if cohesion_force > 0 else 0.0,
            crush_overlap=self.crush_overlap if crush else 0.0,
        )

    @property
    def soil_soil(self) -> ContactMaterial:
        return self._contact(self.friction, self.restitution, self.rolling_friction, self.cohesion_force)

    @property
    def soil_ground(self) -> ContactMaterial:
        """Rigid bed bottom: rough, cohesive like the soil it stands for (scaled). No crush limit (nor on the walls):
        a grain yields at each of its contacts with other grains and the tools (the spring stops growing at
        ``crush_overlap``), but a rigid plane does not, so it pushes back in proportion to the overlap. A grain under
        a force chain carries up to ~3 grains above it, each at most k_n x crush_overlap: the bottom holds that at 3 x
        crush_overlap (0.8 r) of overlap, while with the cap it held one grain's share and let the rest sink the
        grain's centre through it (put back; found by the soak: rockrl.bench part=soak)."""
        return self._contact(self.ground_friction, self.restitution, self.rolling_friction,
                             self.ground_cohesion_scale * self.cohesion_force, crush=False)

    @property
    def soil_wall(self) -> ContactMaterial:
        """Side walls of the bed: own friction, no cohesion, no rolling resistance."""
        return self._contact(self.wall_friction, self.restitution, 0.0, 0.0, crush=False)

    def contact_with(self, body_friction: float, restitution: float | None = None,
                     rolling_friction: float | None = None, adhesion_scale: float = 0.0) -> ContactMaterial:
        """ContactMaterial for soil vs another body (rock, steel bucket) of Coulomb ``body_friction``.

        The soil grain is the compliant partner, so k_n is the soil's; restitution defaults to the
        soil's; ``adhesion_scale`` scales the soil cohesion force (0 = no adhesion to the body).
        """
        require(body_friction >= 0.0, "contact.body_friction", "must be >= 0", body_friction)
        e = self.restitution if restitution is None else float(restitution)
        require(MIN_RESTITUTION <= e <= 1.0, "contact.restitution", f"must be in [{MIN_RESTITUTION}, 1]", e)
        mu_r = self.rolling_friction if rolling_friction is None else float(rolling_friction)
        return self._contact(float(body_friction), e, mu_r, adhesion_scale * self.cohesion_force)

    # --- identity -------------------------------------------------------------------------------
    def describe(self) -> dict:
        d = asdict(self)
        d["stable_dt"] = self.stable_dt
        d["contact_time"] = self.contact_time
        d["soil_soil"] = contact_material_dict(self.soil_soil)
        return d

    def fingerprint(self) -> str:
        """Hash of every parameter of the soil (for bed caches): the interface frictions are left out, as no part of
        a bed."""
        d = asdict(self)
        for key in INTERFACE_KEYS:
            del d[key]
        if d.get("contact_damping") == "explicit":
            del d["contact_damping"]  # the default keeps the pre-option hashes (and bed caches)
        if d.get("stiffness_scale") == 1.0:
            del d["stiffness_scale"]  # likewise (k_normal, in the hash, carries a scale other than 1)
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def load_material_cfg(name: str, conf_dir: str | None = None):
    """Load ``conf/material/<name>.yaml`` without Hydra (benchmarks, tests)."""
    from pathlib import Path

    from omegaconf import OmegaConf

    root = Path(conf_dir) if conf_dir else Path(__file__).resolve().parents[2] / "conf"
    path = root / "material" / f"{name}.yaml"
    if not path.exists():
        from rockrl.util.errors import ConfigError

        raise ConfigError(f"material: unknown material {name!r} (no file {path})")
    return OmegaConf.load(path)
