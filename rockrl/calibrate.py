"""Soil calibration: virtual lab tests on a material's DEM particles (CALIBRATION.md).

``python -m rockrl.calibrate material=dirt size=small`` (``size=small`` fits a 2-core CPU in minutes;
``size=default`` has larger specimens, meant for the GPU machine). The run dir receives
``calibration.json``, ``calibration.md`` (the printed table) and ``calibration.png`` (plots).
``fit=true`` fits the particle block to the macro table instead (rockrl.calibration_fit).

Tests (all at the fidelity's particle radius, ``sim.particle.radius``; SI units):

* **Direct shear** at >= 3 normal stresses: a specimen prepared exactly like a bed
  (:func:`rockrl.sim.bed.generate_beds`: rain, then settle at the true parameters) sits in a split box
  whose walls are frozen soil spheres (rough, like a real shear box's roughened faces). The upper frame
  and the lid move at the shear speed; the lid is servo-controlled to a constant normal force. Gravity is
  off in the rig (lab specimens' self-weight is negligible next to the applied stress), so the normal
  stress on the shear plane is exactly (lid reaction + upper-frame vertical reaction) / area. Peak shear
  stress vs normal stress -> least-squares Mohr-Coulomb line tau = c + sigma tan(phi).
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

The rig reuses :class:`rockrl.sim.dem.SoilDEM` unchanged (its own rebuild and force kernels); the
kernels here only (a) sum the contact reactions on each kinematic group and (b) integrate free particles
while driving the kinematic ones (frozen walls, moving frame, servo lid). They run on CPU and CUDA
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

from rockrl.config import CONF_DIR
from rockrl.util.console import say
from rockrl.util.errors import ConfigError, require
from rockrl.util.jsonio import write_json
from rockrl.sim.bed import generate_beds
from rockrl.sim.dem import SoilDEM, velocity_update
from rockrl.sim.materials import SoilMaterial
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
                 servo_max_speed: float, approach_speed: float, dt: float,
                 servo_integral: wp.array(dtype=float), group_velocity: wp.array(dtype=wp.vec3)):
    """Per env: MOVING group at the drive velocity; LID at the drive's x and a servo z velocity.

    The servo holds the normal force carried by the shear plane, F_z = lid + upper-frame vertical
    reactions (the fixed frame's wall friction restrains dilation; the lid compensates). PI law on the
    error e = F_z - F_target (N): v_z = K (e + 1/(4 tau) int e dt), |v_z| <= max speed, K = 1/(tau k)
    (m/s per N) with k the specimen stiffness: the plant dF/dt = -k v_z then has a double closed-loop
    pole at -1/(2 tau) (critically damped) and tracks a steady dilation rate without offset.
    """
    e = wp.tid()
    v = drive_velocity[e]
    group_velocity[e * NUM_GROUPS + FIXED] = wp.vec3(0.0)
    group_velocity[e * NUM_GROUPS + MOVING] = v
    fz = reaction[e * NUM_GROUPS + LID][2] + reaction[e * NUM_GROUPS + MOVING][2]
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
def rig_integrate_kernel(pos: wp.array(dtype=wp.vec3), vel: wp.array(dtype=wp.vec3),
                         omega: wp.array(dtype=wp.vec3), force: wp.array(dtype=wp.vec3),
                         torque: wp.array(dtype=wp.vec3), inv_mass: wp.array(dtype=float),
                         inv_inertia: wp.array(dtype=float), group: wp.array(dtype=wp.int32),
                         particles_per_env: int, group_velocity: wp.array(dtype=wp.vec3), dt: float,
                         implicit: int, damp_lin: wp.array(dtype=float), damp_ang: wp.array(dtype=float)):
    """Free particles: rockrl.sim.dem.velocity_update (as SoilDEM.integrate); kinematic ones follow their group."""
    i = wp.tid()
    g = group[i]
    if g == FREE:
        v, w = velocity_update(i, vel, omega, force, torque, inv_mass, inv_inertia, implicit, damp_lin, damp_ang, dt)
    else:
        v = group_velocity[(i // particles_per_env) * NUM_GROUPS + g]
        w = wp.vec3(0.0)
    vel[i] = v
    omega[i] = w
    pos[i] = pos[i] + v * dt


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
                 gravity=(0.0, 0.0, -9.81)):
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
        self.gravity = self.dem.gravity
        self.steps_summed = 0

    @property
    def dt(self) -> float:
        return self.dem.dt

    def substep(self) -> None:
        d = self.dem
        if d._substep_count % d.rebuild_interval == 0:  # fixed schedule: the rig's integrator flags no env
            d.rebuild_neighbors()
        d.compute_forces()
        self.reaction.zero_()
        wp.launch(group_reaction_kernel, d.num_particles, inputs=[
            d.force, d.inv_mass, self.group, self.particles_per_env, self.gravity, self.reaction,
            self.reaction_sum], device=self.device)
        wp.launch(drive_kernel, self.num_envs, inputs=[
            self.reaction, self.drive_velocity, self.lid_target_force, float(self.servo_gain),
            float(self.servo_time), float(self.servo_max_speed), float(self.approach_speed), d.dt,
            self.servo_integral, self.group_velocity], device=self.device)
        wp.launch(rig_integrate_kernel, d.num_particles, inputs=[
            d.pos, d.vel, d.omega, d.force, d.torque, d.inv_mass, d.inv_inertia, self.group,
            self.particles_per_env, self.group_velocity, d.dt, d.implicit_damping, d.damp_lin, d.damp_ang],
            device=self.device)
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
            friction_scale=None, cohesion_scale=None) -> tuple[Rig, np.ndarray, float]:
    """The split box of the direct-shear test around the prepared specimens ``spec`` (one env each): rough walls
    of frozen spheres (the lower frame FIXED, the upper MOVING, split at mid-height), a servo lid (LID) whose target
    force is ``stresses[k]`` Pa times the box area in env k, gravity off. ``travel`` (m): the room the upper frame
    gets to move in +x. ``friction_scale`` / ``cohesion_scale`` (num_envs,): SoilDEM's per-env multipliers of the
    soil-soil friction and cohesion force (the box and lid are soil spheres, so they scale too, as when the particle
    value itself changes); None = 1. Returns (rig, per-particle group, box area m^2)."""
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
    if friction_scale is not None:
        rig.dem.friction_scale.assign(np.asarray(friction_scale, np.float32))
    if cohesion_scale is not None:
        rig.dem.cohesion_scale.assign(np.asarray(cohesion_scale, np.float32))
    area0 = L * W
    k_specimen = material.youngs_modulus * area0 / H
    rig.servo_time = float(cfg.servo_time)
    rig.servo_gain = 1.0 / (rig.servo_time * k_specimen)
    rig.servo_max_speed = float(cfg.servo_max_speed)
    rig.lid_target_force.assign(np.asarray(stresses, np.float32) * area0)
    rig.approach_speed = float(cfg.approach_speed)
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


def shear_box(material: SoilMaterial, sim_cfg, cfg, spec: dict, stresses, device: str,
              friction_scale=None, cohesion_scale=None) -> dict:
    """Shear the prepared specimens ``spec`` (one env each, normal stress ``stresses[k]`` Pa for env k) in
    :func:`box_rig`'s split box. Returns per-env peak and residual stresses (Pa) and curves."""
    L, W = float(cfg.length), float(cfg.width)
    e = len(stresses)
    u_max = float(cfg.max_displacement_fraction) * L
    rig, group, area0 = box_rig(material, sim_cfg, cfg, spec, stresses, device, travel=u_max,
                                friction_scale=friction_scale, cohesion_scale=cohesion_scale)
    walls_n = int((group != FREE).sum())
    # consolidation under the normal load, frame at rest
    t = consolidate(rig, np.asarray(stresses) * area0, float(cfg.consolidation_time))
    rig.run(0.1)
    consolidation_s = t + 0.1
    rig.mean_reaction()
    # shear at constant speed; record time-mean reactions per sample
    v = float(cfg.shear_speed)
    rig.set_drive((v, 0.0, 0.0))
    n_samples = int(cfg.samples)
    dt_sample = u_max / v / n_samples
    disp, tau, sigma = [], [], []
    lid_z0 = None
    dil = []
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
    return {
        "tau_peak": tau_s[ipk, np.arange(e)], "sigma_peak": sig_s[ipk, np.arange(e)],
        "tau_res": tau[-tail:].mean(axis=0), "sigma_res": sigma[-tail:].mean(axis=0),
        "curves": {"displacement_m": disp.tolist(), "shear_stress_pa": tau.T.tolist(),
                   "normal_stress_pa": sigma.T.tolist(), "lid_rise_m": dil.T.tolist()},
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
        "critical_height_m": critical_cut_height(material),
        "healthy": rig.health() == 0,
    }


def critical_cut_height(material: SoilMaterial) -> float:
    """Critical height (m) of an unsupported vertical cut, H_c = 4 c / gamma tan(45 deg + phi/2), gamma = rho g
    (Rankine active pressure integrated over the face, Terzaghi): a cut lower than H_c stands. Half of it,
    2 c / gamma tan(45 deg + phi/2), is the tension-crack depth, not a stability limit."""
    gamma = material.bulk_density * 9.81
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
# report
# --------------------------------------------------------------------------------------------------
def targets(material: SoilMaterial, tol: dict, cut_height: float) -> dict:
    """Acceptance windows from the material's macro table; the cut's expected verdict for ``cut_height`` (m)."""
    c = material.bulk_cohesion_pa
    return {
        "friction_angle_rad": (material.internal_friction_angle - tol["friction_angle_rad"],
                               material.internal_friction_angle + tol["friction_angle_rad"]),
        "cohesion_pa": ((1 - tol["cohesion_fraction"]) * c, (1 + tol["cohesion_fraction"]) * c) if c > 0
        else (-tol["cohesionless_pa"], tol["cohesionless_pa"]),
        "bulk_density_kg_m3": ((1 - tol["density_fraction"]) * material.bulk_density,
                               (1 + tol["density_fraction"]) * material.bulk_density),
        "vertical_cut": cut_expectation(cut_height, critical_cut_height(material), tol["cut_band_fraction"]),
        "youngs_modulus_pa": ((1 - tol["youngs_fraction"]) * material.youngs_modulus,
                              (1 + tol["youngs_fraction"]) * material.youngs_modulus),
    }


# the lab tests by name (conf/calibrate.yaml `tests`), in the order they run
LAB_TESTS = {"shear": direct_shear, "density": bulk_density, "repose": angle_of_repose, "cut": vertical_cut,
             "stiffness": oedometer}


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
    if "cut" in out:
        out["vertical_cut_stands"] = out["cut"]["vertical_cut_stands"]
        out["vertical_cut"] = "stands" if out["vertical_cut_stands"] else "collapses"
    tgt = targets(material, OmegaConf.to_container(cfg.tolerance, resolve=True), float(sz.cut.height))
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

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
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
