"""Soil calibration: virtual lab tests on a material's DEM particles (CALIBRATION.md).

``python -m rockrl.calibrate material=dirt size=small`` (``size=small`` fits a 2-core CPU in minutes;
``size=default`` has larger specimens, meant for the GPU machine). The run dir receives
``calibration.json``, ``calibration.md`` (the printed table) and ``calibration.png`` (plots).
``fit=true`` fits the particle block to the macro table instead (rockrl.calibration_fit).

Tests (all at the fidelity's particle radius, ``sim.particle.radius``; SI units):

* **Direct shear** at >= 3 normal stresses: a specimen prepared exactly like a bed
  (:func:`rockrl.sim.bed.generate_beds`: rain, then settle at the true parameters) sits in a split box
  whose walls are frozen soil spheres (rough, like a real shear box's roughened faces). The upper frame
  and the lid move at the shear speed; the lid is servo-controlled to a constant normal force. The upper
  frame is held in z while the specimen consolidates and floats in z while it is sheared (a free, weightless
  body: the usual DEM direct-shear set-up), so grains wedged in it cannot load it; its vertical reaction (~0)
  is reported. Gravity is off in the rig (lab specimens' self-weight is negligible next to the applied stress),
  so the normal stress on the shear plane is exactly (lid reaction + upper-frame vertical reaction) / area. Peak
  shear stress vs normal stress -> least-squares Mohr-Coulomb line tau = c + sigma tan(phi).
* **Bulk density**: a deep bed made by the production bed generator; density = sphere volume inside an
  interior slab (exact cap volumes in z, centres counted in x, y) times the particle density / slab volume.
* **Angle of repose** (fixed-base heap): a column prepared in a tube of frozen spheres stands on a
  raised disk of frozen spheres; the tube is taken away at once, the column collapses, the overflow
  falls off the disk; angle = atan(apex height / disk radius) of the cone left on the disk.
* **Stiffness** (oedometer, :func:`oedometer`): the direct-shear box with both frames at rest, the lid loading the
  specimen through the working stress range and unloading it; the constrained modulus M of the loading branch (and
  of the unloading one) and Young's modulus E = M (1 + nu)(1 - 2 nu)/(1 - nu) at a stated Poisson's ratio, beside the
  table's E, which reaches the particles only through k_n (rockrl.sim.materials).
* **Vertical cut**: a short block (height ``cut.height``, default the bed depth 0.4 m) freed the same
  way; it *stands* when fewer than 5 % of its particles move more than one mean radius. Expected verdict
  from the table's critical height (:func:`critical_cut_height`, :func:`cut_expectation`).
* **Cutting** (:func:`blade_cut`): a flat steel blade (the bucket's contact law and the material's steel friction,
  ``material.interface.steel_friction``) at rake 60 deg
  pushed at 0.3 m/s through a prepared bed spanning its width between frictionless walls (plane strain), 5 grain
  diameters deep, gravity on; the steady horizontal force per metre beside the Fundamental Earthmoving Equation
  (:func:`fee_blade_force`) with the table's phi, c, rho, the face's mobilised friction and the measured surcharge.
  The blade is a plate, not particles: :class:`BladeRig` adds its contact forces to the Rig's step.

The rig reuses :class:`rockrl.sim.dem.SoilDEM` unchanged (its own rebuild and force kernels); the
kernels here only (a) sum the contact reactions on each kinematic group, (b) integrate free particles
while driving the kinematic ones (frozen walls, moving frame, servo lid), flagging the envs due for a list rebuild
as SoilDEM.integrate does, and (c) add the blade's plate contacts (rockrl.sim.contact.sphere_contact_wrench, as the
bucket's) to that step. They run on CPU and CUDA
unchanged (atomics for the sums, no host sync inside a substep).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp
from omegaconf import DictConfig, OmegaConf

from rockrl.config import CONF_DIR, complete
from rockrl.util.console import say
from rockrl.util.errors import ConfigError, require
from rockrl.util.jsonio import write_json
from rockrl.sim.bed import generate_beds
from rockrl.sim.contact import ContactMaterial, sphere_contact_wrench
from rockrl.sim.dem import REBUILD_DUE, SOIL_SCALES, Grains, ImplicitDashpots, RebuildState, SoilDEM, velocity_update
from rockrl.sim.materials import INTERFACE_KEYS, SoilMaterial
from rockrl.sim.warp_utils import init_warp, resolve_device

# no kernel here is differentiated: built without adjoints (a third of the CPU build time)
wp.set_module_options({"enable_backward": False})

# kinematic groups of the rig
FREE = 0  # soil: integrated
FIXED = 1  # lower shear frame, tube walls at rest
MOVING = 2  # upper shear frame / column tube: prescribed velocity
LID = 3  # shear-box lid: prescribed x velocity, servo-controlled z velocity
NUM_GROUPS = 4

STANDS_DISPLACED_FRACTION = 0.05  # a cut stands if <= 5 % of its particles moved more than one radius


# --------------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------------
@wp.kernel
def group_reaction_kernel(force: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float),
                          group: wp.array(dtype=wp.int32), particles_per_env: int, gravity: wp.vec3,
                          reaction: wp.array(dtype=wp.vec3), reaction_sum: wp.array(dtype=wp.vec3)):
    """Contact force (N) on every kinematic group, per env: force minus the particle's weight."""
    i = wp.tid()
    g = group[i]
    if g == FREE:
        return
    f = force[i] - gravity / inv_mass[i]
    k = (i // particles_per_env) * NUM_GROUPS + g
    wp.atomic_add(reaction, k, f)
    wp.atomic_add(reaction_sum, k, f)


@wp.kernel
def drive_kernel(reaction: wp.array(dtype=wp.vec3), drive_velocity: wp.array(dtype=wp.vec3),
                 lid_target_force: wp.array(dtype=float), servo_gain: float, servo_time: float,
                 servo_max_speed: float, approach_speed: float, frame_inv_mass: float, frame_min_rise: float,
                 dt: float, servo_integral: wp.array(dtype=float), frame_vz: wp.array(dtype=float),
                 frame_rise: wp.array(dtype=float), group_velocity: wp.array(dtype=wp.vec3)):
    """Per env: MOVING group at the drive velocity; LID at the drive's x and a servo z velocity.

    The servo holds the normal force carried by the shear plane, F_z = lid + upper-frame vertical
    reactions. PI law on the error e = F_z - F_target (N): v_z = K (e + 1/(4 tau) int e dt), |v_z| <= max speed,
    K = 1/(tau k) (m/s per N) with k the specimen stiffness: the plant dF/dt = -k v_z then has a double closed-loop
    pole at -1/(2 tau) (critically damped) and tracks a steady dilation rate without offset.

    ``frame_inv_mass`` > 0 (1/kg): the MOVING group (the shear box's upper frame) floats in z, a free, weightless
    rigid body of that mass (semi-implicit Euler, as a grain: v_z += dt F_z / m): its time-mean vertical reaction is
    its inertia only, so the frame carries no normal load, the lid all of it (the usual DEM direct-shear set-up).
    ``frame_vz`` (m/s) and ``frame_rise`` (m) are its z velocity and travel; at ``frame_rise`` = ``frame_min_rise``
    (m, < 0) it rests on a stop (clear of the lower frame). ``frame_inv_mass`` 0: the drive's z.
    """
    e = wp.tid()
    v = drive_velocity[e]
    group_velocity[e * NUM_GROUPS + FIXED] = wp.vec3(0.0)
    frame_fz = reaction[e * NUM_GROUPS + MOVING][2]
    if frame_inv_mass > 0.0:
        fvz = frame_vz[e] + frame_fz * frame_inv_mass * dt
        rise = frame_rise[e] + fvz * dt
        if rise < frame_min_rise:  # lands on its stop (inelastic)
            fvz = (frame_min_rise - frame_rise[e]) / dt
            rise = frame_min_rise
        frame_vz[e] = wp.where(rise > frame_min_rise, fvz, 0.0)
        frame_rise[e] = rise
        v = wp.vec3(v[0], v[1], fvz)
    group_velocity[e * NUM_GROUPS + MOVING] = v
    fz = reaction[e * NUM_GROUPS + LID][2] + frame_fz
    target = lid_target_force[e]
    err = fz - target
    vz = float(0.0)
    if fz < 0.25 * target:  # not yet in contact: approach at constant speed, no integral wind-up
        vz = -approach_speed
    elif servo_gain > 0.0:
        integral = servo_integral[e] + err * dt
        vz = wp.clamp(servo_gain * (err + integral / (4.0 * servo_time)), -servo_max_speed, servo_max_speed)
        if vz > 0.0 and reaction[e * NUM_GROUPS + LID][2] < 0.1 * target:
            # the frame alone carries the load (soil wedged in it): lifting a lid that carries nothing
            # cannot lower it; hold the lid and stop the integral (no wind-up, the lid stays on)
            vz = 0.0
            integral = servo_integral[e]
        servo_integral[e] = integral
    group_velocity[e * NUM_GROUPS + LID] = wp.vec3(v[0], 0.0, vz)


@wp.kernel
def rig_integrate_kernel(grains: Grains, dashpots: ImplicitDashpots, rebuild: RebuildState,
                         group: wp.array(dtype=wp.int32), group_velocity: wp.array(dtype=wp.vec3), dt: float):
    """Free particles: rockrl.sim.dem.velocity_update (as SoilDEM.integrate); kinematic ones follow their group.
    An env where a particle moved more than ``rebuild.trigger`` (m) from its list's reference is due for a rebuild,
    as in SoilDEM.integrate."""
    i = wp.tid()
    g = group[i]
    env = i // grains.particles_per_env
    if g == FREE:
        v, w = velocity_update(grains, dashpots, i, dt)
    else:
        v = group_velocity[env * NUM_GROUPS + g]
        w = wp.vec3(0.0)
    grains.vel[i] = v
    grains.omega[i] = w
    x = grains.pos[i] + v * dt
    grains.pos[i] = x
    if wp.length(x - rebuild.pos_at_rebuild[i]) > rebuild.trigger:
        rebuild.due[env] = REBUILD_DUE


# --------------------------------------------------------------------------------------------------
# rig: SoilDEM + kinematic groups
# --------------------------------------------------------------------------------------------------
class Rig:
    """A SoilDEM whose particles carry a kinematic group (FREE soil, FIXED/MOVING walls, LID).

    ``pos``/``radius``/``group``: numpy (num_envs, P, 3) / (num_envs, P) / (P,) -- every env has the
    same group layout. ``box``: dict x_min, x_max, y_half_width, z_bottom, height of SoilDEM's own
    container (its bottom is the ground of the heap tests; keep its walls away from the rig).
    """

    def __init__(self, material: SoilMaterial, pos, radius, group, box: dict, sim_cfg, device: str,
                 gravity=None):
        """``gravity``: the rig's vector (m/s^2), default (0, 0, -``sim.gravity``); the lab rigs pass 0."""
        if gravity is None:
            gravity = (0.0, 0.0, -float(complete(sim_cfg, "sim").gravity))
        pos = np.asarray(pos, np.float64)
        e, p = pos.shape[:2]
        bed_cfg = {"x_min": box["x_min"], "x_max": box["x_max"], "y_half_width": box["y_half_width"],
                   "depth": box["height"], "surface_z": box["z_bottom"] + box["height"]}
        nb = dict(OmegaConf.to_container(sim_cfg.neighbor, resolve=True)) if "neighbor" in sim_cfg else {}
        nb["grid_height"] = box["height"]
        # the rig runs without sleeping grains, as it was calibrated (sim.sleep is the env's)
        self.dem = SoilDEM(e, p, material, bed_cfg, {"neighbor": nb}, device=device, gravity=gravity, allow_sleep=False)
        self.dem.set_state(pos.reshape(-1, 3), radius=np.asarray(radius).reshape(-1))
        self.device = device
        self.num_envs, self.particles_per_env = e, p
        self.group_np = np.asarray(group, np.int32)
        self.group = wp.array(np.tile(self.group_np, e), dtype=wp.int32, device=device)
        k = e * NUM_GROUPS
        self.reaction = wp.zeros(k, dtype=wp.vec3, device=device)
        self.reaction_sum = wp.zeros(k, dtype=wp.vec3, device=device)
        self.group_velocity = wp.zeros(k, dtype=wp.vec3, device=device)
        self.drive_velocity = wp.zeros(e, dtype=wp.vec3, device=device)
        self.lid_target_force = wp.zeros(e, dtype=float, device=device)
        self.servo_gain = 0.0  # m/s per N; 0 = lid held still (no lid in the test)
        self.servo_time = 1.0  # s
        self.servo_integral = wp.zeros(e, dtype=float, device=device)  # N s
        self.servo_max_speed = 0.0
        self.approach_speed = 0.0  # m/s, lid descent while it carries < 25 % of its target force
        self.frame_inv_mass = 0.0  # 1/kg; > 0: the MOVING group floats in z, a free body (drive_kernel)
        self.frame_min_rise = -1.0e3  # m, the floating group's stop (lowest z travel)
        self.frame_mass = 0.0  # kg, the floating group's (box_rig: the upper frame's spheres)
        self.frame_vz = wp.zeros(e, dtype=float, device=device)  # m/s, the floating group's z velocity
        self.frame_rise = wp.zeros(e, dtype=float, device=device)  # m, the floating group's z travel
        self.gravity = self.dem.gravity
        self.steps_summed = 0

    @property
    def dt(self) -> float:
        return self.dem.dt

    def substep(self) -> None:
        d = self.dem
        d.rebuild_if_scheduled(d._substep_count)
        d.compute_forces()
        self.reaction.zero_()
        wp.launch(group_reaction_kernel, d.num_particles, inputs=[
            d.force, d.inv_mass, self.group, self.particles_per_env, self.gravity, self.reaction,
            self.reaction_sum], device=self.device)
        wp.launch(drive_kernel, self.num_envs, inputs=[
            self.reaction, self.drive_velocity, self.lid_target_force, float(self.servo_gain),
            float(self.servo_time), float(self.servo_max_speed), float(self.approach_speed), float(self.frame_inv_mass),
            float(self.frame_min_rise), d.dt, self.servo_integral, self.frame_vz, self.frame_rise,
            self.group_velocity], device=self.device)
        wp.launch(rig_integrate_kernel, d.num_particles, inputs=[
            d.grains, d.dashpots, d.rebuild_state, self.group, self.group_velocity, d.dt], device=self.device)
        d._substep_count += 1
        self.steps_summed += 1

    def run(self, duration: float) -> None:
        for _ in range(max(1, int(round(duration / self.dt)))):
            self.substep()

    def mean_reaction(self) -> np.ndarray:
        """Time-mean contact force (N) on each group since the last call, (num_envs, NUM_GROUPS, 3)."""
        out = self.reaction_sum.numpy().reshape(self.num_envs, NUM_GROUPS, 3) / max(1, self.steps_summed)
        self.reaction_sum.zero_()
        self.steps_summed = 0
        return out

    def set_drive(self, velocity) -> None:
        self.drive_velocity.assign(np.tile(np.asarray(velocity, np.float32), (self.num_envs, 1)))

    def state(self) -> dict:
        return self.dem.state_numpy()

    def move_group(self, g: int, offset) -> None:
        """Translate every particle of group ``g`` by ``offset`` (m) between tests (host side), rebuild
        the lists (the moved spheres leave their contacts)."""
        pos = self.dem.pos.numpy().reshape(self.num_envs, self.particles_per_env, 3)
        pos[:, self.group_np == g] += np.asarray(offset, np.float32)
        self.dem.pos.assign(pos.reshape(-1, 3))
        self.dem.rebuild_neighbors()

    def health(self) -> int:
        st = self.dem.state_numpy()
        ok = all(np.isfinite(st[k]).all() for k in ("pos", "vel", "omega"))
        return 0 if ok and self.dem.overflow_count.numpy().sum() == 0 else 1


# --------------------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------------------
def wall_lattice(corner, u, v, length_u: float, length_v: float, spacing: float) -> np.ndarray:
    """Centres of a square lattice of spheres covering a rectangle (corner + s u + t v), ends included."""
    nu = max(1, int(math.ceil(length_u / spacing - 1e-6))) + 1
    nv = max(1, int(math.ceil(length_v / spacing - 1e-6))) + 1
    s = np.linspace(0.0, length_u, nu)
    t = np.linspace(0.0, length_v, nv)
    ss, tt = np.meshgrid(s, t, indexing="ij")
    return (np.asarray(corner, float)[None] + ss.reshape(-1, 1) * np.asarray(u, float)[None]
            + tt.reshape(-1, 1) * np.asarray(v, float)[None])


def tube_walls(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, r: float) -> np.ndarray:
    """Four vertical walls of spheres (radius r) whose inner faces are the planes x0, x1, y0, y1,
    centres from z0 to z1 (a tube around the box [x0, x1] x [y0, y1])."""
    ex, ey = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)
    ez = (0.0, 0.0, 1.0)
    h = z1 - z0
    w = [wall_lattice((x0 - r, y0 - r, z0), ey, ez, y1 - y0 + 2 * r, h, 2 * r),
         wall_lattice((x1 + r, y0 - r, z0), ey, ez, y1 - y0 + 2 * r, h, 2 * r),
         wall_lattice((x0 - r, y0 - r, z0), ex, ez, x1 - x0 + 2 * r, h, 2 * r),
         wall_lattice((x0 - r, y1 + r, z0), ex, ez, x1 - x0 + 2 * r, h, 2 * r)]
    return np.concatenate(w)


def prepare_specimen(material: SoilMaterial, sim_cfg, length: float, width: float, height: float,
                     seeds, device: str) -> dict:
    """Soil block [0, length] x [-width/2, width/2] x [0, height] prepared as a production bed."""
    cfg = {"bed": {"x_min": 0.0, "x_max": length, "y_half_width": 0.5 * width, "depth": height,
                   "surface_z": height},
           "neighbor": OmegaConf.to_container(sim_cfg.neighbor, resolve=True),
           "bed_bank": {"settle_time": float(sim_cfg.bed_bank.settle_time)}}
    cfg["neighbor"]["grid_height"] = height + 1.0
    return generate_beds(material, cfg, list(seeds), device)


def slab_sphere_volume(z_centre, radius, z_lo: float, z_hi: float) -> np.ndarray:
    """Volume (m^3) of each sphere inside the slab z_lo <= z <= z_hi (exact spherical caps)."""
    z = np.asarray(z_centre, float)
    r = np.asarray(radius, float)

    def below(h):  # volume of the part of a sphere below height h above its bottom, h in [0, 2r]
        h = np.clip(h, 0.0, 2.0 * r)
        return math.pi * h * h * (3.0 * r - h) / 3.0

    return below(z_hi - (z - r)) - below(z_lo - (z - r))


# --------------------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------------------
def shear_levels(cfg) -> list[float]:
    """The normal stresses (Pa) of a direct-shear config, checked."""
    levels = [float(s) for s in cfg.normal_stresses_pa]
    require(len(levels) >= 3, "shear.normal_stresses_pa", "needs >= 3 values for a Mohr-Coulomb fit", levels)
    require(min(levels) > 0, "shear.normal_stresses_pa", "must be > 0", levels)
    return levels


def mohr_coulomb(sigma, tau) -> tuple[float, float, float]:
    """Least-squares line tau = c + sigma tan(phi) (Pa): returns (phi rad, c Pa, r^2)."""
    sigma, tau = np.asarray(sigma, float), np.asarray(tau, float)
    slope, intercept = np.polyfit(sigma, tau, 1)
    ss_res = float(((tau - (slope * sigma + intercept)) ** 2).sum())
    ss_tot = float(((tau - tau.mean()) ** 2).sum())
    return float(math.atan(slope)), float(intercept), 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0


def box_rig(material: SoilMaterial, sim_cfg, cfg, spec: dict, stresses, device: str, travel: float = 0.0,
            scales: dict | None = None) -> tuple[Rig, np.ndarray, float]:
    """The split box of the direct-shear test around the prepared specimens ``spec`` (one env each): rough walls
    of frozen spheres (the lower frame FIXED, the upper MOVING, split at mid-height), a servo lid (LID) whose target
    force is ``stresses[k]`` Pa times the box area in env k, gravity off. ``travel`` (m): the room the upper frame
    gets to move in +x; the upper frame is fixed in z until :func:`float_upper_frame`. ``scales``: SoilDEM's per-env
    multipliers of the soil-soil material by attribute name (``friction_scale``, ``cohesion_scale``,
    ``rolling_scale``), each (num_envs,); the box and lid are soil spheres, so they scale too, as when the particle
    value itself changes; a name left out = 1. Returns (rig, per-particle group, box area m^2)."""
    L, W, H = float(cfg.length), float(cfg.width), float(cfg.height)
    e = len(stresses)
    require(spec["pos"].shape[0] == e, "shear", "one specimen per normal stress", spec["pos"].shape[0])
    r = material.particle_radius
    gap = 0.5 * r  # between lower and upper frame: no frame-frame contact, no grain escapes
    clear = max(0.25 * r, 2.0 * material.cohesion_gap)  # lid to frame
    z_split = 0.5 * H
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    bottom = wall_lattice((-r, -0.5 * W - r, -r), ex, ey, L + 2 * r, W + 2 * r, 2 * r)
    lower = np.concatenate([bottom, tube_walls(0, L, -0.5 * W, 0.5 * W, r, z_split - 0.5 * gap - r, r)])
    upper = tube_walls(0, L, -0.5 * W, 0.5 * W, z_split + 0.5 * gap + r, H + 0.6 * H, r)
    top = float((spec["pos"][:, :, 2] + spec["radius"]).max())
    lid = wall_lattice((r + clear, -0.5 * W + r + clear, top + r + 0.002), ex, ey,
                       L - 2 * (r + clear), W - 2 * (r + clear), 2 * r)
    walls = np.concatenate([lower, upper, lid])
    group = np.concatenate([np.full(spec["pos"].shape[1], FREE), np.full(len(lower), FIXED),
                            np.full(len(upper), MOVING), np.full(len(lid), LID)]).astype(np.int32)
    pos = np.concatenate([spec["pos"], np.broadcast_to(walls, (e,) + walls.shape)], axis=1)
    rad = np.concatenate([spec["radius"], np.full((e, len(walls)), r)], axis=1)
    box = {"x_min": -1.0, "x_max": L + travel + 1.0, "y_half_width": 0.5 * W + 1.0, "z_bottom": -1.0,
           "height": 2.0 * H + 2.0}
    rig = Rig(material, pos, rad, group, box, sim_cfg, device, gravity=(0.0, 0.0, 0.0))
    for name, values in (scales or {}).items():
        require(name in SOIL_SCALES, "scales", f"must name SoilDEM's per-env multipliers {SOIL_SCALES}", name)
        getattr(rig.dem, name).assign(np.asarray(values, np.float32))
    area0 = L * W
    k_specimen = material.youngs_modulus * area0 / H
    rig.servo_time = float(cfg.servo_time)
    rig.servo_gain = 1.0 / (rig.servo_time * k_specimen)
    rig.servo_max_speed = float(cfg.servo_max_speed)
    rig.lid_target_force.assign(np.asarray(stresses, np.float32) * area0)
    rig.approach_speed = float(cfg.approach_speed)
    rig.frame_mass = len(upper) * material.mass_of(r)  # kg, the upper frame's spheres (float_upper_frame)
    rig.frame_min_rise = -0.5 * gap  # its stop: half the frames' gap below its start, clear of the lower frame
    rig.set_drive((0.0, 0.0, 0.0))
    return rig, group, area0


def consolidate(rig: Rig, target_force, max_time: float, chunk: float = 0.05) -> float:
    """Run the rig, frames at rest, until the lid's and the upper frame's vertical reactions are within 3 % of
    ``target_force`` (N, per env) over a whole ``chunk`` (s), or ``max_time`` (s) passed; returns the time run."""
    t, target = 0.0, np.asarray(target_force, float)
    rig.mean_reaction()
    while t < max_time:
        rig.run(chunk)
        t += chunk
        rea = rig.mean_reaction()
        if np.all(np.abs(rea[:, LID, 2] + rea[:, MOVING, 2] - target) < 0.03 * target):
            break
    return t


def float_upper_frame(rig: Rig) -> None:
    """Let :func:`box_rig`'s upper frame float in z from now on: a free, weightless body of its spheres' mass
    (drive_kernel) on a stop half the frames' gap below where it is now; it still follows the drive in x and y."""
    rig.frame_inv_mass = 1.0 / rig.frame_mass
    rig.frame_vz.zero_()
    rig.frame_rise.zero_()


def shear_box(material: SoilMaterial, sim_cfg, cfg, spec: dict, stresses, device: str,
              scales: dict | None = None) -> dict:
    """Shear the prepared specimens ``spec`` (one env each, normal stress ``stresses[k]`` Pa for env k) in
    :func:`box_rig`'s split box. The upper frame is held in z while the specimen consolidates (as a lab box's
    alignment screws) and floats in z from then on (:func:`float_upper_frame`): the lid carries the normal load, the
    frame's vertical reaction (~0) is reported. ``scales``: per-env soil multipliers, as :func:`box_rig`'s. Returns
    per-env peak and residual stresses (Pa) and curves."""
    L, W = float(cfg.length), float(cfg.width)
    e = len(stresses)
    u_max = float(cfg.max_displacement_fraction) * L
    rig, group, area0 = box_rig(material, sim_cfg, cfg, spec, stresses, device, travel=u_max,
                                scales=scales)
    walls_n = int((group != FREE).sum())
    # consolidation under the normal load, frame at rest; then the frame floats and the lid takes up its share
    t = consolidate(rig, np.asarray(stresses) * area0, float(cfg.consolidation_time))
    float_upper_frame(rig)
    t += consolidate(rig, np.asarray(stresses) * area0, float(cfg.consolidation_time))
    rig.run(0.1)
    consolidation_s = t + 0.1
    rig.mean_reaction()
    # shear at constant speed; record time-mean reactions per sample
    v = float(cfg.shear_speed)
    rig.set_drive((v, 0.0, 0.0))
    n_samples = int(cfg.samples)
    dt_sample = u_max / v / n_samples
    disp, tau, sigma, frame_fz = [], [], [], []
    lid_z0 = None
    dil, frame_dz = [], []
    frame_z0 = rig.frame_rise.numpy().copy()
    for k in range(n_samples):
        rig.run(dt_sample)
        rea = rig.mean_reaction()
        u = (k + 0.5) * dt_sample * v
        area = (L - u) * W  # contact area of the two halves
        shear_force = -(rea[:, MOVING, 0] + rea[:, LID, 0])
        normal_force = rea[:, LID, 2] + rea[:, MOVING, 2]
        disp.append(u)
        tau.append(shear_force / area)
        sigma.append(normal_force / area)
        frame_fz.append(rea[:, MOVING, 2])
        frame_dz.append(rig.frame_rise.numpy() - frame_z0)
        lid_z = rig.dem.pos.numpy().reshape(e, -1, 3)[:, group == LID, 2].mean(axis=1)
        lid_z0 = lid_z if lid_z0 is None else lid_z0
        dil.append(lid_z - lid_z0)
    disp, tau, sigma, dil = np.asarray(disp), np.asarray(tau), np.asarray(sigma), np.asarray(dil)
    # peak of the running mean over ~10 % of the travel (smooths contact-force noise)
    win = max(1, n_samples // 10)
    kern = np.ones(win) / win
    tau_s = np.stack([np.convolve(tau[:, j], kern, mode="valid") for j in range(e)], axis=1)
    sig_s = np.stack([np.convolve(sigma[:, j], kern, mode="valid") for j in range(e)], axis=1)
    ipk = tau_s.argmax(axis=0)
    tail = max(1, n_samples // 5)
    frame_fz, frame_dz = np.asarray(frame_fz), np.asarray(frame_dz)
    load = np.asarray(stresses, float) * area0  # the target normal force sigma A
    frame_s = np.stack([np.convolve(frame_fz[:, j], kern, mode="valid") for j in range(e)], axis=1)
    # grains out of the box (through the frames' gap, which opens as the upper frame rises): centre beyond a side wall
    soil = rig.dem.pos.numpy().reshape(e, -1, 3)[:, group == FREE]
    out = (soil[..., 0] < 0.0) | (soil[..., 0] > L + u_max) | (np.abs(soil[..., 1]) > 0.5 * W)
    return {
        "tau_peak": tau_s[ipk, np.arange(e)], "sigma_peak": sig_s[ipk, np.arange(e)],
        "tau_res": tau[-tail:].mean(axis=0), "sigma_res": sigma[-tail:].mean(axis=0),
        "curves": {"displacement_m": disp.tolist(), "shear_stress_pa": tau.T.tolist(),
                   "normal_stress_pa": sigma.T.tolist(), "lid_rise_m": dil.T.tolist(),
                   "frame_vertical_force_n": frame_fz.T.tolist(), "frame_rise_m": frame_dz.T.tolist()},
        # the upper frame's vertical reaction / sigma A: at the peak (smoothed as tau) and its largest sample
        "frame_load_fraction_at_peak": frame_s[ipk, np.arange(e)] / load,
        "frame_load_fraction_max": np.abs(frame_fz).max(axis=0) / load,
        "frame_rise_m": frame_dz[-1], "lid_rise_m": dil[-1], "escaped_grains": out.sum(axis=1),
        "wall_particles": walls_n, "consolidation_s": consolidation_s, "healthy": rig.health() == 0,
    }


def direct_shear(material: SoilMaterial, sim_cfg, cfg, device: str, seed: int = 0) -> dict:
    """Direct shear at each of ``cfg.normal_stresses_pa`` (one env each); Mohr-Coulomb fit of the peaks."""
    L, W, H = float(cfg.length), float(cfg.width), float(cfg.height)
    levels = shear_levels(cfg)
    replicates = int(cfg.get("replicates", 1))
    require(replicates >= 1, "shear.replicates", "must be >= 1", replicates)
    stresses = levels * replicates  # one env (own specimen, own seed) per normal stress and replicate
    spec = prepare_specimen(material, sim_cfg, L, W, H, [seed + k for k in range(len(stresses))], device)
    sh = shear_box(material, sim_cfg, cfg, spec, stresses, device)
    phi, c, r2 = mohr_coulomb(sh["sigma_peak"], sh["tau_peak"])
    phi_r, c_r, _ = mohr_coulomb(sh["sigma_res"], sh["tau_res"])
    return {
        "friction_angle_rad": phi,
        "cohesion_pa": c,
        "r2": r2,
        "residual_friction_angle_rad": phi_r,
        "residual_cohesion_pa": c_r,
        "target_normal_stress_pa": stresses,
        "normal_stress_at_peak_pa": sh["sigma_peak"].tolist(),
        "peak_shear_stress_pa": sh["tau_peak"].tolist(),
        "residual_shear_stress_pa": sh["tau_res"].tolist(),
        "curves": sh["curves"],
        "frame_load_fraction_at_peak": sh["frame_load_fraction_at_peak"].tolist(),
        "frame_load_fraction_max": sh["frame_load_fraction_max"].tolist(),
        "frame_rise_m": sh["frame_rise_m"].tolist(), "lid_rise_m": sh["lid_rise_m"].tolist(),
        "escaped_grains": sh["escaped_grains"].tolist(),
        "specimen": {"length_m": L, "width_m": W, "height_m": H,
                     "particles": int(spec["pos"].shape[1]), "wall_particles": sh["wall_particles"]},
        "consolidation_s": sh["consolidation_s"],
        "healthy": sh["healthy"],
    }


def oedometric_to_youngs(constrained_modulus: float, poisson_ratio: float) -> float:
    """Young's modulus (Pa) of an isotropic linear-elastic solid from its constrained (oedometric) modulus M (Pa):
    E = M (1 + nu)(1 - 2 nu) / (1 - nu)."""
    nu = float(poisson_ratio)
    return float(constrained_modulus) * (1.0 + nu) * (1.0 - 2.0 * nu) / (1.0 - nu)


def oedometer(material: SoilMaterial, sim_cfg, cfg, device: str, seed: int = 0) -> dict:
    """Stiffness: one-dimensional (oedometric) compression in the direct-shear box with both frames at rest (rigid,
    rough side walls: no lateral strain), gravity off. The servo lid loads each specimen (``cfg.replicates``, one env
    and seed each) through ``cfg.stresses_pa`` and then unloads to ``cfg.unload_to_pa``; at each level, once the
    lid's force is within 3 % of its target, the lid height and force are averaged over ``cfg.hold_time``.

    Strain eps = settlement of the lid / the specimen height under the first level. The constrained modulus of the
    loading branch is the least-squares slope of sigma against eps over the loading levels (the working range), the
    unloading one the secant of the unloading step (elastic: stiffer in a granular packing, whose first loading
    also rearranges grains). Young's modulus from each by :func:`oedometric_to_youngs` with ``cfg.poisson_ratio``.
    The table's E is judged against the loading branch (soil tables give the first-loading modulus). The side walls'
    friction carries part of the lid's force, so the specimen's mean stress is a little below the lid's (H/L 0.6)."""
    L, W, H = float(cfg.length), float(cfg.width), float(cfg.height)
    levels = [float(x) for x in cfg.stresses_pa]
    require(len(levels) >= 2 and all(b > a > 0 for a, b in zip(levels, levels[1:])), "stiffness.stresses_pa",
            "must be >= 2 increasing stresses > 0 Pa", levels)
    unload = float(cfg.unload_to_pa)
    require(0 < unload < levels[-1], "stiffness.unload_to_pa", f"must be in (0, {levels[-1]}) Pa", unload)
    nu = float(cfg.poisson_ratio)
    require(0.0 <= nu < 0.5, "stiffness.poisson_ratio", "must be in [0, 0.5)", nu)
    reps = int(cfg.replicates)
    require(reps >= 1, "stiffness.replicates", "must be >= 1", reps)
    spec = prepare_specimen(material, sim_cfg, L, W, H, [seed + k for k in range(reps)], device)
    rig, group, area = box_rig(material, sim_cfg, cfg, spec, [levels[0]] * reps, device)
    r = material.particle_radius
    stress, lid_z, held = [], [], 0.0
    for level in levels + [unload]:
        rig.lid_target_force.assign(np.full(reps, level * area, np.float32))
        held += consolidate(rig, np.full(reps, level * area), float(cfg.consolidation_time))
        rig.mean_reaction()
        zs = []
        for _ in range(5):  # the lid height averaged over the hold, in 5 samples
            rig.run(float(cfg.hold_time) / 5)
            zs.append(rig.dem.pos.numpy().reshape(reps, -1, 3)[:, group == LID, 2].mean(axis=1))
        held += float(cfg.hold_time)
        stress.append(rig.mean_reaction()[:, LID, 2] / area)
        lid_z.append(np.mean(zs, axis=0))
    stress, lid_z = np.asarray(stress), np.asarray(lid_z)  # (levels + 1, reps)
    h0 = lid_z[0] - r  # the specimen's top is the lid spheres' bottom; its bottom is z = 0
    strain = (lid_z[0] - lid_z) / h0
    n = len(levels)
    m_load = np.array([np.polyfit(strain[:n, j], stress[:n, j], 1)[0] for j in range(reps)])
    m_unload = (stress[n - 1] - stress[n]) / (strain[n - 1] - strain[n])
    return {
        "constrained_modulus_pa": float(m_load.mean()),
        "constrained_modulus_unloading_pa": float(m_unload.mean()),
        "youngs_modulus_pa": oedometric_to_youngs(m_load.mean(), nu),
        "youngs_modulus_unloading_pa": oedometric_to_youngs(m_unload.mean(), nu),
        "per_specimen_constrained_modulus_pa": m_load.tolist(),
        "per_specimen_constrained_modulus_unloading_pa": m_unload.tolist(),
        "poisson_ratio": nu, "target_stress_pa": levels + [unload],
        "stress_pa": stress.T.tolist(), "strain": strain.T.tolist(), "specimen_height_m": h0.tolist(),
        "particles": int(spec["pos"].shape[1]), "simulated_s": held, "healthy": rig.health() == 0,
    }


def bulk_density(material: SoilMaterial, sim_cfg, cfg, device: str, seed: int = 0) -> dict:
    """Settled density of a deep bed made by the production generator, in an interior slab."""
    L, W, H = float(cfg.length), float(cfg.width), float(cfg.depth)
    spec = prepare_specimen(material, sim_cfg, L, W, H, [seed], device)
    pos, rad = spec["pos"][0], spec["radius"][0]
    d = 2.0 * material.particle_radius
    top = pos[:, 2] + rad
    surface = float(np.mean(np.sort(top)[-max(1, len(top) // 10):]))  # mean top of the highest 10 %
    # interior: two diameters from the bottom, the side walls and the surface (their layering excluded)
    z_lo, z_hi = 2.0 * d, surface - 2.0 * d
    margin = 2.0 * d
    require(z_hi - z_lo > d, "density.depth", "too shallow for an interior slab", H)
    inside = ((pos[:, 0] > margin) & (pos[:, 0] < L - margin) & (np.abs(pos[:, 1]) < 0.5 * W - margin))
    v_solid = slab_sphere_volume(pos[inside, 2], rad[inside], z_lo, z_hi).sum()
    v_slab = (L - 2 * margin) * (W - 2 * margin) * (z_hi - z_lo)
    phi = float(v_solid / v_slab)
    mass_total = float((material.particle_density * 4.0 / 3.0 * math.pi * rad**3).sum())
    return {
        "solid_fraction": phi,
        "bulk_density_kg_m3": phi * material.particle_density,
        "bed_density_kg_m3": mass_total / (L * W * surface),  # whole bed up to its mean top surface
        "surface_z_m": surface, "target_surface_z_m": H,
        "slab_m": [z_lo, z_hi], "particles": int(len(rad)),
    }


def disk_lattice(centre, radius: float, z: float, r: float) -> np.ndarray:
    """Centres of touching spheres (radius r) on a square lattice covering a disk (m)."""
    n = int(math.ceil(radius / (2 * r)))
    g = np.arange(-n, n + 1) * 2.0 * r
    gx, gy = np.meshgrid(g, g, indexing="ij")
    keep = np.hypot(gx, gy) <= radius - r + 1e-9
    pts = np.stack([gx[keep] + centre[0], gy[keep] + centre[1], np.full(keep.sum(), z)], axis=1)
    return pts


def _column(material, sim_cfg, side: float, height: float, device: str, seed: int,
            platform_radius: float = 0.0, platform_height: float = 0.0):
    """Block [0, side] x [-side/2, side/2] inside a tube (removed by the test), standing on the ground
    (SoilDEM's rough, cohesive bottom at z = 0) or, with ``platform_radius`` > 0, on a disk of frozen
    spheres (centres at ``platform_height``) whose overflow falls to the ground.
    Returns the Rig, its free-particle mask and the base height (m) the block stands on."""
    spec = prepare_specimen(material, sim_cfg, side, side, height, [seed], device)
    r = material.particle_radius
    base = 0.0
    parts, groups = [spec["pos"][0]], [np.full(spec["pos"].shape[1], FREE)]
    radii = [spec["radius"][0]]
    if platform_radius > 0:
        plat = disk_lattice((0.5 * side, 0.0), platform_radius, platform_height, r)
        base = platform_height + r
        parts.append(plat), groups.append(np.full(len(plat), FIXED)), radii.append(np.full(len(plat), r))
    parts[0] = parts[0] + np.array([0.0, 0.0, base])
    tube = tube_walls(0.0, side, -0.5 * side, 0.5 * side, base + r, base + height + 2.0 * r, r)
    parts.append(tube), groups.append(np.full(len(tube), MOVING)), radii.append(np.full(len(tube), r))
    group = np.concatenate(groups).astype(np.int32)
    spread = 2.5 * height + side
    box = {"x_min": -spread, "x_max": side + spread, "y_half_width": 0.5 * side + spread, "z_bottom": 0.0,
           "height": 3.0 * height + base + 1.0}
    rig = Rig(material, np.concatenate(parts)[None], np.concatenate(radii)[None], group, box, sim_cfg, device)
    return rig, group == FREE, base


def _remove_tube_and_settle(rig: Rig, duration: float) -> None:
    """Take the tube away at once (its spheres are soil-like, cohesive: lifting it would drag the
    column up), then let the soil move for ``duration`` s."""
    rig.move_group(MOVING, (0.0, 0.0, 1.0e3))
    rig.set_drive((0.0, 0.0, 0.0))
    rig.run(duration)


def angle_of_repose(material: SoilMaterial, sim_cfg, cfg, device: str, seed: int = 0) -> dict:
    """Fixed-base heap: a column collapses onto a raised disk of radius R, the overflow falls off;
    the angle of the cone left on the disk is atan(h / R), h = apex height above the disk. A surface
    envelope (highest sphere top per ring of one diameter) is fitted over the disk as a cross-check."""
    side, height, R = float(cfg.side), float(cfg.height), float(cfg.platform_radius)
    require(R <= 0.5 * side * math.sqrt(2.0) + 1e-9, "repose.platform_radius",
            "must be <= the column's half-diagonal (the column must cover the disk)", R)
    rig, free, base = _column(material, sim_cfg, side, height, device, seed, R, float(cfg.platform_height))
    _remove_tube_and_settle(rig, float(cfg.duration))
    st = rig.state()
    pos, rad = st["pos"][0][free], st["radius"][0][free]
    on_disk = pos[:, 2] > base
    pos, rad = pos[on_disk], rad[on_disk]
    rho = np.linalg.norm(pos[:, :2] - np.array([0.5 * side, 0.0]), axis=1)
    top = pos[:, 2] + rad - base
    d = 2.0 * material.particle_radius
    apex = float(np.sort(top[rho < d])[-1]) if np.any(rho < d) else float(top.max())
    edges = np.arange(0.0, R + d, d)
    rb, zb = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (rho >= lo) & (rho < hi)
        if m.any():
            rb.append(0.5 * (lo + hi))
            zb.append(float(top[m].max()))
    rb, zb = np.asarray(rb), np.asarray(zb)
    slope_env = -np.polyfit(rb, zb, 1)[0] if len(rb) >= 2 else float("nan")
    return {
        "angle_of_repose_rad": float(math.atan(max(apex, 0.0) / R)),
        "envelope_angle_rad": float(math.atan(max(slope_env, 0.0))),
        "apex_height_m": apex, "platform_radius_m": R, "particles_on_disk": int(on_disk.sum()),
        "envelope": {"radius_m": rb.tolist(), "height_m": zb.tolist()},
        "column": {"side_m": side, "height_m": height, "particles": int(free.sum())},
        "healthy": rig.health() == 0,
    }


def vertical_cut(material: SoilMaterial, sim_cfg, cfg, device: str, seed: int = 0) -> dict:
    """A block of height ``cfg.height`` freed on all four sides: does it stand?"""
    side, height = float(cfg.side), float(cfg.height)
    rig, free, _ = _column(material, sim_cfg, side, height, device, seed)
    before = rig.state()["pos"][0][free]
    _remove_tube_and_settle(rig, float(cfg.duration))
    after = rig.state()["pos"][0][free]
    moved = np.linalg.norm(after - before, axis=1) > material.particle_radius
    top_before = np.sort(before[:, 2])[-max(1, len(before) // 10):].mean()
    top_after = np.sort(after[:, 2])[-max(1, len(after) // 10):].mean()
    frac = float(moved.mean())
    return {
        "vertical_cut_stands": bool(frac <= STANDS_DISPLACED_FRACTION),
        "displaced_fraction": frac,
        "height_retained": float((top_after + material.particle_radius) / (top_before + material.particle_radius)),
        "cut_height_m": height,
        "critical_height_m": critical_cut_height(material, float(complete(sim_cfg, "sim").gravity)),
        "healthy": rig.health() == 0,
    }


def critical_cut_height(material: SoilMaterial, gravity: float) -> float:
    """Critical height (m) of an unsupported vertical cut, H_c = 4 c / gamma tan(45 deg + phi/2), gamma = rho g
    (``gravity`` g in m/s^2, sim.gravity; Rankine active pressure integrated over the face, Terzaghi): a cut lower
    than H_c stands. Half of it, 2 c / gamma tan(45 deg + phi/2), is the tension-crack depth, not a stability
    limit."""
    gamma = material.bulk_density * gravity
    return 4.0 * material.bulk_cohesion_pa / gamma * math.tan(0.25 * math.pi + 0.5 * material.internal_friction_angle)


CUT_VERDICTS = ("stands", "collapses", "no verdict")


def cut_expectation(cut_height: float, critical_height: float, band: float) -> str:
    """What the table predicts for a vertical cut of ``cut_height`` (m): "stands" below (1 - band) H_c,
    "collapses" above (1 + band) H_c, "no verdict" in between (the band covers the uncertainty of H_c
    that the calibration's seed scatter of c and phi leaves, CALIBRATION.md)."""
    require(0.0 <= band < 1.0, "tolerance.cut_band_fraction", "must be in [0, 1)", band)
    if cut_height < (1.0 - band) * critical_height:
        return "stands"
    if cut_height > (1.0 + band) * critical_height:
        return "collapses"
    return "no verdict"


# --------------------------------------------------------------------------------------------------
# cutting: a flat blade against the Fundamental Earthmoving Equation
# --------------------------------------------------------------------------------------------------
def fee_blade_force(depth: float, width: float, rake: float, friction_angle: float, cohesion: float,
                    unit_weight: float, interface_friction: float, adhesion: float = 0.0,
                    surcharge: float = 0.0) -> dict:
    """Fundamental Earthmoving Equation (Reece 1964, Proc. Instn Mech. Engrs 179(3F); McKyes 1985, Soil Cutting and
    Tillage, Elsevier): the force on a flat blade of width w (m) at rake alpha (rad, from the horizontal, the
    blade leaning back from its tip) cutting at depth d (m), from a planar soil wedge failing on a plane from the tip
    at beta (rad, from the horizontal) to the surface, Mohr-Coulomb soil (phi rad, c Pa, gamma = rho g N/m^3), blade
    interface friction delta (rad) and adhesion c_a (Pa), surcharge q (Pa) on the wedge's top:

        P = w (gamma d^2 N_gamma + c d N_c + q d N_q + c_a d N_ca)
        D = cos(alpha + delta) + sin(alpha + delta) cot(beta + phi)
        N_gamma = (cot alpha + cot beta) / (2 D)        N_c  = (1 + cot beta cot(beta + phi)) / D
        N_q     = (cot alpha + cot beta) / D            N_ca = (1 - cot alpha cot(beta + phi)) / D

    P (N) acts on the soil at delta from the blade's normal: horizontal H = P sin(alpha + delta), vertical (upward on
    the soil) V = P cos(alpha + delta). The wedge's statics (weight, surcharge, cohesion and friction on the failure
    plane, P and adhesion on the blade) give these N for any beta; the failing wedge is the beta in (0, pi/2) with the
    least P (one beta for all terms, as McKyes). alpha = pi/2, delta = 0 is Rankine's passive force
    P = w (gamma d^2 K_p / 2 + 2 c d sqrt(K_p)), K_p = tan^2(pi/4 + phi/2); alpha = pi/2, c = 0 is Coulomb's.

    Returns H and V (N), P (N), beta (rad) and the N factors at beta."""
    from scipy.optimize import minimize_scalar

    require(depth > 0 and width > 0, "blade", "depth and width must be > 0", (depth, width))
    require(0.0 < rake <= 0.5 * math.pi, "blade.rake_deg", "must be in (0, 90] deg", math.degrees(rake))
    require(0.0 < friction_angle < 0.5 * math.pi, "material.macro.internal_friction_rad", "must be in (0, pi/2)",
            friction_angle)
    require(0.0 <= interface_friction < 0.5 * math.pi, "blade interface friction", "must be in [0, pi/2)",
            interface_friction)
    a, phi, delta = float(rake), float(friction_angle), float(interface_friction)
    cot_a = math.cos(a) / math.sin(a)

    def factors(beta):
        cot_b, cot_bp = 1.0 / np.tan(beta), 1.0 / np.tan(beta + phi)
        den = math.cos(a + delta) + math.sin(a + delta) * cot_bp
        return (0.5 * (cot_a + cot_b) / den, (1.0 + cot_b * cot_bp) / den, (cot_a + cot_b) / den,
                (1.0 - cot_a * cot_bp) / den, den)

    def force(beta):
        n_g, n_c, n_q, n_ca, den = factors(beta)
        p = width * (unit_weight * depth**2 * n_g + cohesion * depth * n_c + surcharge * depth * n_q
                     + adhesion * depth * n_ca)
        return np.where(den > 0.0, p, np.inf)

    grid = np.linspace(1e-4, 0.5 * math.pi - 1e-4, 4001)
    k = int(np.argmin(force(grid)))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    beta = float(minimize_scalar(lambda b: float(force(b)), bounds=(lo, hi), method="bounded",
                                 options={"xatol": 1e-10}).x)
    p = float(force(beta))
    n_g, n_c, n_q, n_ca, _ = factors(beta)
    return {"horizontal_n": p * math.sin(a + delta), "vertical_n": p * math.cos(a + delta), "total_n": p,
            "beta_rad": beta, "n_gamma": float(n_g), "n_c": float(n_c), "n_q": float(n_q), "n_ca": float(n_ca)}


def material_variant(material: SoilMaterial, radius: float | None = None, **particle) -> SoilMaterial:
    """``material`` rebuilt by SoilMaterial.from_cfg from its own table at another mean ``radius`` (m; None = its
    own) and with the ``particle`` entries (conf/material keys, e.g. wall_friction=0.0) replaced."""
    r0 = material.particle_radius
    macro = {"cohesion_pa": material.bulk_cohesion_pa, "density_kg_m3": material.bulk_density,
             "max_density_kg_m3": material.max_density, "youngs_modulus_pa": material.youngs_modulus,
             "internal_friction_rad": material.internal_friction_angle, "dilatancy_rad": material.dilatancy_angle,
             "swell_factor": material.swell_factor, "repose_compaction_rate": material.repose_compaction_rate}
    part = {k: getattr(material, k) for k in (
        "solid_fraction", "coordination_number", "friction", "rolling_friction", "restitution",
        "tangential_stiffness_ratio", "cohesion_scale", "stiffness_scale", "ground_friction", "ground_cohesion_scale",
        "wall_friction")}
    part["cohesion_gap_fraction"] = material.cohesion_gap / r0
    part["crush_overlap_fraction"] = material.crush_overlap / (r0 * (1.0 - material.polydispersity))
    for k, v in particle.items():
        require(k in part, f"material.particle.{k}", "unknown particle key", v)
        part[k] = float(v)
    interface = {k: getattr(material, k) for k in INTERFACE_KEYS}
    return SoilMaterial.from_cfg({"name": material.name, "macro": macro, "interface": interface, "particle": part},
                                 r0 if radius is None else float(radius), material.polydispersity,
                                 material.dt_fraction, material.contact_damping)


def equivalent_surface(pos, radius, area: float, z_ref: float, z_slab: float) -> float:
    """Height (m) of a bed's dividing surface: z_ref + (solid volume above z_ref) / (phi A), phi the solid fraction
    of the slab [z_slab, z_ref] (exact sphere caps), A (m^2) the bed's plan area: the top of a bed of the interior
    packing holding the same solid above z_ref."""
    z = np.asarray(pos)[:, 2]
    phi = slab_sphere_volume(z, radius, z_slab, z_ref).sum() / (area * (z_ref - z_slab))
    return float(z_ref + slab_sphere_volume(z, radius, z_ref, math.inf).sum() / (phi * area))


BLADE_FACE = wp.constant(0)  # parts of the blade whose reactions are summed apart
BLADE_TIP = wp.constant(1)
BLADE_TOP = wp.constant(2)
BLADE_PARTS = 3


@wp.kernel
def blade_contact_kernel(pos: wp.array(dtype=wp.vec3), vel: wp.array(dtype=wp.vec3),
                         omega: wp.array(dtype=wp.vec3), radius: wp.array(dtype=float),
                         inv_mass: wp.array(dtype=float), group: wp.array(dtype=wp.int32), particles_per_env: int,
                         bottom: wp.array(dtype=wp.vec3), length: wp.array(dtype=float), up: wp.vec3,
                         half_thickness: float, offset: float, speed: float, mat: ContactMaterial, dt: float,
                         hist_t: wp.array(dtype=wp.vec3), hist_r: wp.array(dtype=wp.vec3),
                         blade_force: wp.array(dtype=wp.vec3), blade_torque: wp.array(dtype=wp.vec3),
                         force_sum: wp.array(dtype=wp.vec3)):
    """Free grain i vs its env's blade: a steel plate of half-thickness t (m) around the segment from ``bottom[e]``
    + ``offset`` x (m) along the unit vector ``up`` (in the x-z plane) for ``length[e]`` m, unbounded in y, moving at
    ``speed`` (m/s) in +x. The contact law and material of the bucket (rockrl.sim.world: sphere_contact_wrench, the
    grain's k_n, m_eff = the grain's mass). Writes the wrench on the grain (N, N m) and adds the force (N, on the soil)
    into ``force_sum[e * BLADE_PARTS + part]``, part BLADE_FACE (the flat faces), BLADE_TIP (the rounded lower edge)
    or BLADE_TOP (the upper edge)."""
    i = wp.tid()
    blade_force[i] = wp.vec3(0.0)
    blade_torque[i] = wp.vec3(0.0)
    if group[i] != FREE:
        return
    e = i // particles_per_env
    x = pos[i]
    r = radius[i]
    b = bottom[e] + wp.vec3(offset, 0.0, 0.0)
    q = wp.vec3(x[0] - b[0], 0.0, x[2] - b[2])
    s_raw = wp.dot(q, up)
    s = wp.clamp(s_raw, 0.0, length[e])
    d = q - s * up
    dist = wp.length(d)
    overlap = r + half_thickness - dist
    if overlap <= 0.0 or dist < 1.0e-9:
        hist_t[i] = wp.vec3(0.0)
        hist_r[i] = wp.vec3(0.0)
        return
    n = d / dist
    arm = r - 0.5 * overlap
    v_rel = vel[i] + wp.cross(omega[i], -arm * n) - wp.vec3(speed, 0.0, 0.0)
    w = sphere_contact_wrench(mat, n, overlap, arm, v_rel, omega[i], r, 1.0 / inv_mass[i], hist_t[i], hist_r[i], dt)
    hist_t[i] = w.tangential_spring
    hist_r[i] = w.rolling_spring
    blade_force[i] = w.force
    blade_torque[i] = w.torque
    part = BLADE_FACE
    if s_raw <= 0.0:
        part = BLADE_TIP
    elif s_raw >= length[e]:
        part = BLADE_TOP
    wp.atomic_add(force_sum, e * BLADE_PARTS + part, w.force)


@wp.kernel
def blade_kick_kernel(pos: wp.array(dtype=wp.vec3), vel: wp.array(dtype=wp.vec3), omega: wp.array(dtype=wp.vec3),
                      inv_mass: wp.array(dtype=float), inv_inertia: wp.array(dtype=float),
                      blade_force: wp.array(dtype=wp.vec3), blade_torque: wp.array(dtype=wp.vec3), dt: float):
    """After a Rig substep: the blade wrench of the substep's start state through the same semi-implicit Euler step
    (v += h F/m, omega += h T/I, x += h^2 F/m), so the step is that of soil + blade forces together."""
    i = wp.tid()
    dv = blade_force[i] * (inv_mass[i] * dt)
    vel[i] = vel[i] + dv
    omega[i] = omega[i] + blade_torque[i] * (inv_inertia[i] * dt)
    pos[i] = pos[i] + dv * dt


class BladeRig(Rig):
    """A Rig of free soil and, per env, a rigid flat blade (:func:`blade_contact_kernel`) at rake ``rake`` (rad, from
    the horizontal, leaning back from its tip) driven at ``speed`` (m/s) in +x. ``bottom`` (num_envs, 3): the centre
    of the plate's rounded lower edge at the start (m); ``length`` (num_envs,): the plate's length along the rake
    (m); ``half_thickness`` (m); ``friction``: the blade-soil Coulomb friction (no adhesion, the bucket's contact:
    ``material.contact_with``). Explicit contact damping: the blade's contacts then enter the step exactly as
    SoilDEM's own (sim.contact_damping implicit would leave them explicit)."""

    def __init__(self, material: SoilMaterial, pos, radius, box: dict, sim_cfg, device: str, rake: float, bottom,
                 length, half_thickness: float, friction: float, speed: float):
        p = np.asarray(pos).shape[1]
        super().__init__(material, pos, radius, np.full(p, FREE, np.int32), box, sim_cfg, device)
        n = self.dem.num_particles
        self.rake, self.speed, self.half_thickness = float(rake), float(speed), float(half_thickness)
        self.up = wp.vec3(-math.cos(self.rake), 0.0, math.sin(self.rake))
        self.normal = np.array([math.sin(self.rake), 0.0, math.cos(self.rake)])  # the face's, into the soil
        self.bottom = wp.array(np.asarray(bottom, np.float32), dtype=wp.vec3, device=device)
        self.length = wp.array(np.asarray(length, np.float32), dtype=float, device=device)
        self.blade_material = material.contact_with(float(friction))
        self.hist_t = wp.zeros(n, dtype=wp.vec3, device=device)
        self.hist_r = wp.zeros(n, dtype=wp.vec3, device=device)
        self.blade_force = wp.zeros(n, dtype=wp.vec3, device=device)
        self.blade_torque = wp.zeros(n, dtype=wp.vec3, device=device)
        self.blade_force_sum = wp.zeros(self.num_envs * BLADE_PARTS, dtype=wp.vec3, device=device)
        self.blade_steps = 0
        self.offset = 0.0  # m travelled

    def substep(self) -> None:
        d = self.dem
        wp.launch(blade_contact_kernel, d.num_particles, inputs=[
            d.pos, d.vel, d.omega, d.radius, d.inv_mass, self.group, self.particles_per_env, self.bottom,
            self.length, self.up, self.half_thickness, float(self.offset), self.speed, self.blade_material, d.dt,
            self.hist_t, self.hist_r, self.blade_force, self.blade_torque, self.blade_force_sum], device=self.device)
        super().substep()
        wp.launch(blade_kick_kernel, d.num_particles, inputs=[
            d.pos, d.vel, d.omega, d.inv_mass, d.inv_inertia, self.blade_force, self.blade_torque, d.dt],
            device=self.device)
        self.offset += self.speed * d.dt
        self.blade_steps += 1

    def mean_blade_force(self) -> np.ndarray:
        """Time-mean force (N) of the blade on the soil since the last call, (num_envs, BLADE_PARTS, 3)."""
        out = self.blade_force_sum.numpy().astype(np.float64).reshape(self.num_envs, BLADE_PARTS, 3)
        out /= max(1, self.blade_steps)
        self.blade_force_sum.zero_()
        self.blade_steps = 0
        return out


def blade_run(material: SoilMaterial, sim_cfg, cfg, depths, device: str, seeds) -> dict:
    """One batched blade test at ``material``'s radius: an env per (depth ``depths[k]`` m, seed), each a bed
    prepared like a production bed (:func:`prepare_specimen`) between the SoilDEM box's frictionless side walls
    (plane strain: the blade spans the width, the 2-D FEE applies). The blade starts clear of the bed's x = 0 end
    (the box's frictionless x_min wall holds the bed there and, later, the soil under the blade's cut), its lowest
    point ``depth`` below the bed's dividing surface (:func:`equivalent_surface`) and its face's top
    ``cfg.freeboard_depths`` x depth above it, and travels ``cfg.travel_depths`` x the deepest depth at
    ``cfg.speed``. Per sample of the travel: the time-mean blade force and the surcharge q (Pa) on the wedge's top:
    the weight of the grains (by centre) above the FEE's failure plane (at the blade's mu) between the face and the
    plane's outcrop, less the wedge's gamma d^2 (cot alpha + cot beta) / 2, per m^2 of the wedge's top (so q also
    takes the wedge's own loosening: the FEE's W + Q is the measured load).
    Steady part: travel >= ``cfg.steady_from_depths`` x depth. H (N/m) is the horizontal force on the whole blade per
    metre of width (its rounded tip's share reported apart); the mobilised interface friction delta = atan(T / N) of
    the face's tangential (down the face) and normal force over the steady part, the FEE's delta (the whole blade's
    resultant also holds the tip's push on the soil under the cut, which the FEE's wedge does not carry: its angle to
    the face normal, and the FEE at it, are reported beside)."""
    rake = math.radians(float(cfg.rake_deg))
    require(math.radians(60.0) - 1e-9 <= rake <= 0.5 * math.pi, "blade.rake_deg", "must be in [60, 90]", cfg.rake_deg)
    # null: the bucket's, the material's soil-steel friction (material.interface.steel_friction)
    friction = float(cfg.friction) if cfg.get("friction") is not None else material.steel_friction
    r = material.particle_radius
    D = 2.0 * r
    depths = [float(x) for x in depths]
    d_max = max(depths)
    width, speed = float(cfg.width), float(cfg.speed)
    t = float(cfg.half_thickness_radii) * r
    g = float(complete(sim_cfg, "sim").gravity)  # m/s^2
    gamma = material.bulk_density * g
    phi, c = material.internal_friction_angle, material.bulk_cohesion_pa
    layout = fee_blade_force(d_max, 1.0, rake, phi, c, gamma, math.atan(friction))  # its beta sets the bed's length
    run_out = d_max / math.tan(layout["beta_rad"])  # the failure plane's outcrop ahead of the tip
    travel = float(cfg.travel_depths) * d_max
    length = travel + run_out + float(cfg.margin_depths) * d_max
    height = d_max + float(cfg.below_tip_diameters) * D
    env_depth = np.repeat(depths, len(seeds))
    spec = prepare_specimen(material, sim_cfg, length, width, height, list(seeds) * len(depths), device)
    e = len(env_depth)
    z_ref = height - 2.0 * D  # the packing is measured in [z_slab, z_ref], a diameter or more from the bottom
    z_slab = max(D, z_ref - 2.0 * D)
    require(z_ref - z_slab >= D - 1e-9, "blade.below_tip_diameters", "bed too shallow for its surface measurement",
            height)
    surface = np.array([equivalent_surface(spec["pos"][k], spec["radius"][k], length * width, z_ref, z_slab)
                        for k in range(e)])
    n_vec = np.array([math.sin(rake), 0.0, math.cos(rake)])
    t_vec = np.array([math.cos(rake), 0.0, -math.sin(rake)])  # down the face: friction on soil sliding up it
    z_low = surface - env_depth
    r_max = float(spec["radius"].max())
    bottom = np.stack([np.full(e, -t - 1.05 * r_max), np.zeros(e), z_low + t], axis=1)
    face_top = surface + float(cfg.freeboard_depths) * env_depth
    plate_length = (face_top - t * math.cos(rake) - bottom[:, 2]) / math.sin(rake)
    box = {"x_min": 0.0, "x_max": length, "y_half_width": 0.5 * width, "z_bottom": 0.0, "height": height + 1.0}
    rig = BladeRig(material, spec["pos"], spec["radius"], box, sim_cfg, device, rake, bottom, plate_length, t,
                   friction, speed)
    n_samples = int(cfg.samples)
    dt_sample = travel / speed / n_samples
    mass = material.particle_density * 4.0 / 3.0 * math.pi * spec["radius"] ** 3  # (e, P) kg
    cot_a, tan_b, cot_b = 1.0 / math.tan(rake), math.tan(layout["beta_rad"]), 1.0 / math.tan(layout["beta_rad"])
    face_x0 = bottom[:, 0] + t * math.sin(rake) + t * (1.0 + math.cos(rake)) * cot_a  # the face's plane at z_low
    travelled, parts, q = [], [], []
    for _ in range(n_samples):
        rig.run(dt_sample)
        parts.append(rig.mean_blade_force())
        travelled.append(rig.offset - 0.5 * dt_sample * speed)
        pos = rig.dem.pos.numpy().reshape(e, -1, 3)
        qs = []
        for k in range(e):
            dk = env_depth[k]
            tip_x = face_x0[k] + rig.offset  # the face's plane at z_low
            x, z = pos[k, :, 0], pos[k, :, 2] - z_low[k]
            region = (z >= (x - tip_x) * tan_b) & (x >= tip_x - z * cot_a) & (x <= tip_x + dk * cot_b)
            top = dk * (cot_a + cot_b)
            qs.append((g * float(mass[k][region].sum()) / width - gamma * 0.5 * dk * top) / top)
        q.append(qs)
    travelled, parts, q = np.asarray(travelled), np.asarray(parts), np.asarray(q)  # (S,), (S, e, parts, 3), (S, e)
    force = parts.sum(axis=2) / width  # N/m, blade on the soil
    h = force[..., 0]  # the horizontal force on the soil = the draft on the blade
    h_tip = parts[:, :, BLADE_TIP, 0] / width
    normal, tangential = parts[:, :, BLADE_FACE] @ n_vec, parts[:, :, BLADE_FACE] @ t_vec  # the face's, N
    normal_all, tangential_all = force @ n_vec, force @ t_vec  # the whole blade's, N/m
    out = {"particle_radius_m": r, "rake_rad": rake, "blade_friction": friction, "width_m": width,
           "speed_m_s": speed, "bed": {"length_m": length, "height_m": height, "particles": int(spec["pos"].shape[1]),
                                       "surface_m": surface.tolist()},
           "travel_m": travel, "dt_s": rig.dt, "healthy": rig.health() == 0, "depths": []}
    for depth in depths:
        cols = np.flatnonzero(env_depth == depth)
        steady = travelled >= float(cfg.steady_from_depths) * depth
        require(steady.sum() >= 2, "blade.steady_from_depths", "leaves < 2 samples of the travel",
                cfg.steady_from_depths)
        sel = lambda a: a[steady][:, cols]  # noqa: E731
        h_env = sel(h).mean(axis=0)
        delta = math.atan(sel(tangential).mean() / sel(normal).mean())
        resultant = math.atan(sel(tangential_all).mean() / sel(normal_all).mean())
        q_mean = float(sel(q).mean())
        fee = fee_blade_force(depth, 1.0, rake, phi, c, gamma, max(delta, 0.0), surcharge=q_mean)
        fee0 = fee_blade_force(depth, 1.0, rake, phi, c, gamma, max(delta, 0.0))
        fee_mu = fee_blade_force(depth, 1.0, rake, phi, c, gamma, math.atan(friction), surcharge=q_mean)
        fee_res = fee_blade_force(depth, 1.0, rake, phi, c, gamma, max(resultant, 0.0), surcharge=q_mean)
        h_mean = float(h_env.mean())
        out["depths"].append({
            "depth_m": depth, "depth_diameters": depth / D, "horizontal_force_n_m": h_mean,
            "per_specimen_horizontal_force_n_m": h_env.tolist(),
            "sample_std_n_m": float(sel(h).mean(axis=1).std()),
            "tip_horizontal_force_n_m": float(sel(h_tip).mean()),
            "vertical_force_n_m": float(-sel(force[..., 2]).mean()),  # on the blade, up positive
            "interface_friction_rad": delta, "resultant_angle_rad": resultant, "surcharge_pa": q_mean,
            "fee_horizontal_n_m": fee["horizontal_n"], "fee_beta_rad": fee["beta_rad"],
            "fee_no_surcharge_n_m": fee0["horizontal_n"], "fee_full_friction_n_m": fee_mu["horizontal_n"],
            "fee_resultant_angle_n_m": fee_res["horizontal_n"],
            "ratio": h_mean / fee["horizontal_n"],
            "steady_from_m": float(cfg.steady_from_depths) * depth,
            "curve": {"travel_m": travelled.tolist(), "horizontal_force_n_m": h[:, cols].mean(axis=1).tolist(),
                      "surcharge_pa": q[:, cols].mean(axis=1).tolist(),
                      "fee_horizontal_n_m": [fee_blade_force(depth, 1.0, rake, phi, c, gamma, max(delta, 0.0),
                                                             surcharge=qs)["horizontal_n"]
                                             for qs in q[:, cols].mean(axis=1)]},
        })
    return out


def blade_cut(material: SoilMaterial, sim_cfg, cfg, device: str, seed: int = 0) -> dict:
    """Cutting test (:func:`blade_run`) at ``cfg.depths_diameters`` x the material's grain diameter, at its radius
    and at each of ``cfg.finer_radii`` (m; the same depths in m), ``cfg.replicates`` seeds each; the side and end
    walls frictionless (plane strain). The judged case is the finest radius's deepest cut: measured H against the
    FEE's (:func:`fee_blade_force`) with the table's phi, c, rho, the measured delta and surcharge."""
    D = 2.0 * material.particle_radius
    depths = [float(x) * D for x in cfg.depths_diameters]
    require(len(depths) >= 1 and min(depths) > 0, "blade.depths_diameters", "needs >= 1 depth > 0", depths)
    radii = [material.particle_radius] + [float(x) for x in cfg.get("finer_radii", [])]
    seeds = [seed + k for k in range(int(cfg.replicates))]
    runs = [blade_run(material_variant(material, radius=rad, wall_friction=0.0), sim_cfg, cfg, depths, device, seeds)
            for rad in radii]
    best = min(runs, key=lambda x: x["particle_radius_m"])["depths"][-1]
    return {"runs": runs, "ratio": best["ratio"], "horizontal_force_n_m": best["horizontal_force_n_m"],
            "fee_horizontal_n_m": best["fee_horizontal_n_m"], "healthy": all(x["healthy"] for x in runs)}


# --------------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------------
def targets(material: SoilMaterial, tol: dict, cut_height: float, gravity: float) -> dict:
    """Acceptance windows from the material's macro table; the cut's expected verdict for ``cut_height`` (m) under
    ``gravity`` (m/s^2, sim.gravity)."""
    c = material.bulk_cohesion_pa
    out = {
        "friction_angle_rad": (material.internal_friction_angle - tol["friction_angle_rad"],
                               material.internal_friction_angle + tol["friction_angle_rad"]),
        "cohesion_pa": ((1 - tol["cohesion_fraction"]) * c, (1 + tol["cohesion_fraction"]) * c) if c > 0
        else (-tol["cohesionless_pa"], tol["cohesionless_pa"]),
        "bulk_density_kg_m3": ((1 - tol["density_fraction"]) * material.bulk_density,
                               (1 + tol["density_fraction"]) * material.bulk_density),
        "vertical_cut": cut_expectation(cut_height, critical_cut_height(material, gravity), tol["cut_band_fraction"]),
        "youngs_modulus_pa": ((1 - tol["youngs_fraction"]) * material.youngs_modulus,
                              (1 + tol["youngs_fraction"]) * material.youngs_modulus),
    }
    if "blade_fraction" in tol:  # blade force / FEE force
        out["blade_force_ratio"] = (1.0 - tol["blade_fraction"], 1.0 + tol["blade_fraction"])
    return out


# the lab tests by name (conf/calibrate.yaml `tests`), in the order they run
LAB_TESTS = {"shear": direct_shear, "density": bulk_density, "repose": angle_of_repose, "cut": vertical_cut,
             "stiffness": oedometer, "blade": blade_cut}


def run_calibration(cfg: DictConfig, material: SoilMaterial, device: str, tests=tuple(LAB_TESTS)) -> dict:
    """Run the selected tests; returns the calibration dict (the calibration.json content)."""
    size = str(cfg.size)
    require(size in cfg.sizes, "size", f"must be one of {sorted(cfg.sizes)}", size)
    sz = cfg.sizes[size]
    seed = int(cfg.seed)
    out = {"material": material.name, "size": size, "device": device,
           "particle_radius_m": material.particle_radius,
           "particle": {k: getattr(material, k) for k in ("solid_fraction", "friction", "rolling_friction",
                                                         "cohesion_scale", "restitution")},
           "cohesion_force_n": material.cohesion_force, "dt_s": material.stable_dt,
           "dt_fraction": material.dt_fraction, "contact_damping": material.contact_damping, "timings_s": {}}
    for name, fn in LAB_TESTS.items():
        if name not in tests:
            continue
        t0 = time.perf_counter()
        out[name] = fn(material, cfg.sim, sz[name], device, seed)
        out["timings_s"][name] = time.perf_counter() - t0
    if "shear" in out:
        out["friction_angle_rad"] = out["shear"]["friction_angle_rad"]
        out["cohesion_pa"] = out["shear"]["cohesion_pa"]
    if "density" in out:
        out["bulk_density_kg_m3"] = out["density"]["bulk_density_kg_m3"]
    if "repose" in out:
        out["angle_of_repose_rad"] = out["repose"]["angle_of_repose_rad"]
    if "stiffness" in out:
        out["youngs_modulus_pa"] = out["stiffness"]["youngs_modulus_pa"]
    if "blade" in out:
        out["blade_force_ratio"] = out["blade"]["ratio"]
    if "cut" in out:
        out["vertical_cut_stands"] = out["cut"]["vertical_cut_stands"]
        out["vertical_cut"] = "stands" if out["vertical_cut_stands"] else "collapses"
    tgt = targets(material, OmegaConf.to_container(cfg.tolerance, resolve=True), float(sz.cut.height),
                  float(cfg.sim.gravity))
    out["cut_band_fraction"] = float(cfg.tolerance.cut_band_fraction)
    out["targets"] = {k: list(v) if isinstance(v, tuple) else v for k, v in tgt.items()}
    passed = {}
    for k, v in tgt.items():
        if k in out and v != "no verdict":  # a borderline cut is not judged
            passed[k] = bool(out[k] == v) if isinstance(v, str) else bool(v[0] <= out[k] <= v[1])
    out["pass"] = passed
    return out


def table(res: dict) -> str:
    """Markdown table of measured vs target values."""
    rows = [("friction_angle_rad", "internal friction angle (peak)", "rad", "{:.3f}"),
            ("cohesion_pa", "cohesion", "Pa", "{:.0f}"),
            ("bulk_density_kg_m3", "settled bulk density", "kg/m^3", "{:.0f}"),
            ("angle_of_repose_rad", "angle of repose", "rad", "{:.3f}"),
            ("youngs_modulus_pa", "Young's modulus (oedometer, loading)", "Pa", "{:.3g}"),
            ("blade_force_ratio", "blade force / FEE force (finest radius, deepest cut)", "-", "{:.2f}"),
            ("vertical_cut", "vertical cut", "-", "{}")]
    lines = [f"material {res['material']}, size {res['size']}, radius {res['particle_radius_m']} m, "
             f"device {res['device']}", "",
             "| quantity | measured | target | unit | pass |", "|---|---|---|---|---|"]
    for key, label, unit, fmt in rows:
        if key not in res:
            continue
        t = res["targets"].get(key)
        t_txt = "-" if t is None else (t if isinstance(t, str) else f"{fmt.format(t[0])} .. {fmt.format(t[1])}")
        ok = res["pass"].get(key)
        lines.append(f"| {label} | {fmt.format(res[key])} | {t_txt} | {unit} | "
                     f"{'-' if ok is None else ('yes' if ok else 'NO')} |")
    if "shear" in res:
        s = res["shear"]
        lines.append("")
        lines.append("direct shear peaks: " + ", ".join(
            f"sigma {a:.0f} Pa -> tau {b:.0f} Pa" for a, b in zip(s["normal_stress_at_peak_pa"], s["peak_shear_stress_pa"])))
        lines.append(f"fit r^2 {s['r2']:.3f}; residual (last 20 %): phi {s['residual_friction_angle_rad']:.3f} rad, "
                     f"c {s['residual_cohesion_pa']:.0f} Pa")
        if "frame_load_fraction_max" in s:
            lines.append(f"floating upper frame: vertical reaction / sigma A at the peaks "
                         f"{max(map(abs, s['frame_load_fraction_at_peak'])):.3f} at most (any sample "
                         f"{max(s['frame_load_fraction_max']):.3f}); rise over the shear {min(s['frame_rise_m']) * 1e3:.1f}"
                         f" to {max(s['frame_rise_m']) * 1e3:.1f} mm (lid {min(s['lid_rise_m']) * 1e3:.1f} to "
                         f"{max(s['lid_rise_m']) * 1e3:.1f} mm)")
    if "cut" in res:
        c = res["cut"]
        lines.append(f"vertical cut {c['cut_height_m']} m: displaced fraction {c['displaced_fraction']:.3f}, "
                     f"height retained {c['height_retained']:.2f}; critical height of an unsupported cut "
                     f"H_c = 4c/gamma tan(45 deg + phi/2) = {c['critical_height_m']:.2f} m, no verdict within "
                     f"+-{100 * res['cut_band_fraction']:.0f} % of it")
    if "stiffness" in res:
        st = res["stiffness"]
        lines.append(f"oedometer {st['target_stress_pa'][0]:.0f}-{st['target_stress_pa'][-2]:.0f} Pa: constrained "
                     f"modulus {st['constrained_modulus_pa']:.3g} Pa loading, {st['constrained_modulus_unloading_pa']:.3g}"
                     f" Pa unloading to {st['target_stress_pa'][-1]:.0f} Pa (E {st['youngs_modulus_unloading_pa']:.3g} "
                     f"Pa); E = M (1 + nu)(1 - 2 nu)/(1 - nu), nu {st['poisson_ratio']}")
    if "blade" in res:
        lines.append("")
        for run in res["blade"]["runs"]:
            for b in run["depths"]:
                lines.append(
                    f"blade (rake {math.degrees(run['rake_rad']):.0f} deg, {run['speed_m_s']} m/s, radius "
                    f"{run['particle_radius_m']:.3g} m) at {b['depth_m']:.3f} m = {b['depth_diameters']:.1f} "
                    f"diameters: H {b['horizontal_force_n_m']:.0f} N/m (+-{b['sample_std_n_m']:.0f} over the steady "
                    f"samples; tip {b['tip_horizontal_force_n_m']:.0f}), FEE {b['fee_horizontal_n_m']:.0f} N/m "
                    f"(ratio {b['ratio']:.2f}; beta {b['fee_beta_rad']:.3f} rad) at the face's delta "
                    f"{b['interface_friction_rad']:.3f} rad (blade mu {run['blade_friction']}) and surcharge "
                    f"{b['surcharge_pa']:.0f} Pa; FEE without surcharge {b['fee_no_surcharge_n_m']:.0f}, at delta = "
                    f"atan(mu) {b['fee_full_friction_n_m']:.0f}, at the resultant's angle "
                    f"{b['resultant_angle_rad']:.3f} rad {b['fee_resultant_angle_n_m']:.0f} N/m")
    if "density" in res:
        dd = res["density"]
        lines.append(f"density: solid fraction {dd['solid_fraction']:.3f}, whole-bed {dd['bed_density_kg_m3']:.0f} kg/m^3, "
                     f"surface {dd['surface_z_m']:.3f} m (target {dd['target_surface_z_m']:.3f} m)")
    lines.append("timings: " + ", ".join(f"{k} {v:.0f} s" for k, v in res["timings_s"].items()))
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 4 if "blade" in res else 3
    fig, ax = plt.subplots(1, panels, figsize=(5 * panels, 4.5))
    if "shear" in res:
        s = res["shear"]
        u = np.asarray(s["curves"]["displacement_m"])
        levels = sorted(set(s["target_normal_stress_pa"]))
        colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(levels)))
        labelled = set()
        for tau, sn in zip(s["curves"]["shear_stress_pa"], s["target_normal_stress_pa"]):
            k = levels.index(sn)
            ax[0].plot(u * 1e3, np.asarray(tau) / 1e3, color=colours[k],
                       label=None if sn in labelled else f"sigma {sn / 1e3:.0f} kPa")
            labelled.add(sn)
        ax[0].set_xlabel("shear displacement (mm)")
        ax[0].set_ylabel("shear stress (kPa)")
        ax[0].legend(fontsize=7)
        ax[0].set_title("direct shear (replicates share a colour)")
        sig = np.asarray(s["normal_stress_at_peak_pa"])
        ax[1].plot(sig / 1e3, np.asarray(s["peak_shear_stress_pa"]) / 1e3, "o", label="peaks")
        xs = np.linspace(0.0, sig.max() * 1.1, 10)
        ax[1].plot(xs / 1e3, (res["cohesion_pa"] + xs * math.tan(res["friction_angle_rad"])) / 1e3,
                   label=f"fit phi {res['friction_angle_rad']:.3f} rad, c {res['cohesion_pa']:.0f} Pa")
        ax[1].set_xlabel("normal stress (kPa)")
        ax[1].set_ylabel("peak shear stress (kPa)")
        ax[1].legend()
        ax[1].set_title("Mohr-Coulomb")
    if "repose" in res:
        env = res["repose"]["envelope"]
        rb, zb = np.asarray(env["radius_m"]), np.asarray(env["height_m"])
        rp = res["repose"]
        ax[2].plot(rb, zb, "o-", label="surface envelope on the disk")
        ax[2].plot([0.0, rp["platform_radius_m"]], [rp["apex_height_m"], 0.0], "--",
                   label="cone apex -> disk edge")
        ax[2].set_aspect("equal")
        ax[2].set_xlabel("distance from axis (m)")
        ax[2].set_ylabel("height (m)")
        ax[2].set_title(f"heap: repose {math.degrees(res['angle_of_repose_rad']):.1f} deg")
        ax[2].legend()
    if "blade" in res:
        for run in res["blade"]["runs"]:
            for b in run["depths"]:
                cur = b["curve"]
                label = f"r {run['particle_radius_m']:.3g} m, d {b['depth_m']:.2f} m"
                line, = ax[3].plot(cur["travel_m"], np.asarray(cur["horizontal_force_n_m"]) / 1e3, label=label)
                ax[3].plot(cur["travel_m"], np.asarray(cur["fee_horizontal_n_m"]) / 1e3, color=line.get_color(),
                           ls="--")
                ax[3].axvline(b["steady_from_m"], color=line.get_color(), ls=":")
        ax[3].set_xlabel("blade travel (m)")
        ax[3].set_ylabel("horizontal force (kN/m)")
        ax[3].set_title("blade: H (solid), FEE (dashed), steady right of dotted")
        ax[3].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def load_material(cfg: DictConfig) -> SoilMaterial:
    """The material at the fidelity's radius; a bad table stops with one line naming the field and the file."""
    try:
        return SoilMaterial.for_sim(cfg.material, cfg.sim)
    except ConfigError as exc:
        source = cfg.get("_material_file") or str(CONF_DIR / "material" / f"{cfg.material.get('name')}.yaml")
        raise ConfigError(f"{source}: {exc}") from None


def calibrate(cfg: DictConfig, run_dir: Path) -> dict:
    """Entry-point body: build the material at the fidelity's radius, run the tests, write the report."""
    require(str(cfg.size) in cfg.sizes, "size", f"must be one of {sorted(cfg.sizes)}", str(cfg.size))
    init_warp()
    device = resolve_device(str(cfg.device))
    material = load_material(cfg)
    if bool(cfg.get("fit", False)):
        from rockrl.calibration_fit import run_fit

        run_dir.mkdir(parents=True, exist_ok=True)
        return run_fit(cfg, material, device, run_dir)
    tests = [str(t) for t in cfg.tests]
    for t in tests:
        require(t in LAB_TESTS, "tests", f"entries must be {'|'.join(LAB_TESTS)}", t)
    run_dir.mkdir(parents=True, exist_ok=True)
    res = run_calibration(cfg, material, device, tests)
    res["command"] = " ".join(["python -m rockrl.calibrate"] + list(cfg.get("_overrides", [])))
    write_json(run_dir / "calibration.json", res, indent=1)
    txt = table(res)
    (run_dir / "calibration.md").write_text(txt + "\n")
    plot(res, run_dir / "calibration.png")
    say(txt, file=sys.stdout)
    say(f"rockrl.calibrate: wrote {run_dir / 'calibration.json'}, {run_dir / 'calibration.md'}, "
        f"{run_dir / 'calibration.png'}")
    return res


def _hydra_entry():
    from rockrl.config import tool_app

    def run(cfg: DictConfig, hc) -> None:
        from omegaconf import open_dict

        with open_dict(cfg):
            cfg._overrides = list(hc.overrides.task)
            cfg._material_file = str(CONF_DIR / "material" / f"{hc.runtime.choices['material']}.yaml")
        calibrate(cfg, Path(hc.runtime.output_dir))

    return tool_app("calibrate", run)


def main(argv: list[str] | None = None) -> None:
    from rockrl.config import run_cli

    run_cli(_hydra_entry(), argv)


if __name__ == "__main__":
    main()
