"""World: DEM soil + rigid rock + kinematic bucket + CAT 365 manipulator, batched over N envs.

One :meth:`World.step` is one control step (1/60 s) made of ``substeps`` DEM substeps:

```
remember q, clear wrench sums                                      excavator_control_begin   N threads
per substep s = 1..n:
    cylinders: speed limits, strokes, relief valves solved on the  bucket_kinematics         N
    last substep's load and its response to each cylinder's speed;
    machine body (heave/pitch/roll) under that load; bucket pose,
    velocity by finite difference
    rock clump spheres to world                                   rock_spheres_to_world     N*S
    soil-soil + ground/walls + gravity (overwrites soil.force)     SoilDEM.compute_forces    N*P
    the grains near a body (awake ones within the bucket's reach,  soil_body_broadphase      N*P
    in the rock's bounding sphere) listed
    soil <-> bucket mesh, soil <-> rock spheres (two-way)         soil_body_contacts        that list
    rock spheres <-> bucket mesh, ground, walls                    rock_contacts             N*S
    bucket mesh vertices <-> rigid bed bottom                     bucket_floor_contacts     N*V
    rock rigid-body integration (quaternions)                     rock_integrate            N
    soil integration                                               SoilDEM.integrate         N*P
finalize: q += v dt, mean bucket wrench -> cylinder forces (kN),   excavator_control_end     N
          observations
```

Frames. Every array is in the env-local world frame = the base frame of the unloaded machine at rest
(origin at the swing pin, x to the rear, z up). The machine body's heave, pitch (about +y) and roll (about +x)
on its track springs, integrated every substep from the bucket's contact wrench, carry the manipulator about
the ground point under the swing pin, so a machine whose front rises lifts its bucket (the track compliance
feeds back on the tool, and a bucket pressed into the ground lifts the front only as far as it meets resistance). Observations are then expressed in the tilted base frame.

Everything in the step launches preallocated kernels only, so on CUDA the whole control step is captured
once in a CUDA graph and replayed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from rockrl.util.errors import require
from rockrl.sim import excavator as exc
from rockrl.sim.contact import (
    ContactMaterial,
    implicit_beta,
    implicit_contact,
    make_contact_material,
    normal_load_rate,
    scaled_material,
    sphere_contact_wrench,
)
from rockrl.sim.dem import (BODY_HIST_BUCKET, BODY_HIST_ROCK, HEALTH_NEIGHBOR_OVERFLOW, HEALTH_NONFINITE,
                             HEALTH_OUT_OF_BED, HEALTH_RUNAWAY, HEALTH_SKIN_VIOLATION, NUM_WALLS, BedBox, BodyHistories,
                             ContactLists, Grains, ImplicitDashpots, SleepState, WakeZones, active_history, bed_plane,
                             retire_body_histories, retire_history)
from rockrl.sim.warp_utils import compile_notice, init_warp, make_struct, resolve_device

# no kernel here is differentiated: built without adjoints (less build time and a smaller kernel cache)
wp.set_module_options({"enable_backward": False})

NUM_PLANES = NUM_WALLS  # rock contact slots per sphere: the bed box planes (rockrl.sim.dem.bed_plane)
ROCK_FAULT = wp.constant(1 << 12)  # health bit: rock state non-finite or runaway (soil uses the low bits)
# health bit: the rock went through the rigid bed bottom: its CoM, or a clump sphere's centre (an overlap with the
# bottom deeper than the sphere's radius), below it. Nothing is left to hold the rock: fatal (World.FATAL_FLAGS)
ROCK_BELOW_BED = wp.constant(1 << 13)
# health bit: a rock clump sphere's centre inside the bucket's steel (the closed plate slabs, winding-number sign of
# the mesh query: an overlap with a plate deeper than the sphere's radius), seen by any substep's contact query. The
# contact pushes it back out through the nearest face, which past a plate's mid-plane is the far one: the rock
# passing through the shell. A diagnostic (counted, logged), not fatal
ROCK_THROUGH_BUCKET = wp.constant(1 << 14)

# --------------------------------------------------------------------------------------------------
# helpers (wp.func)
# --------------------------------------------------------------------------------------------------


@wp.func
def tilt_rotation(pitch_roll: wp.vec2):
    """Rotation of the machine for pitch (about +y) then roll (about +x)."""
    q_pitch = wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), pitch_roll[0])
    q_roll = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), pitch_roll[1])
    return q_roll * q_pitch


@wp.func
def base_to_world(tilt: wp.quat, pivot: wp.vec3, p: wp.vec3):
    return pivot + wp.quat_rotate(tilt, p - pivot)


@wp.func
def world_to_base(tilt: wp.quat, pivot: wp.vec3, p: wp.vec3):
    return pivot + wp.quat_rotate_inv(tilt, p - pivot)


@wp.func
def world_inverse_inertia(rot: wp.quat, inv_inertia_body: wp.mat33):
    """I^-1 in the world frame, R I_body^-1 R^T (1/(kg m^2))."""
    R = wp.quat_to_matrix(rot)
    return R * inv_inertia_body * wp.transpose(R)


@wp.func
def rigid_point_mass(inv_mass: float, inv_inertia_world: wp.mat33, lever: wp.vec3, normal: wp.vec3):
    """Effective mass (kg) of a rigid body at a contact point along ``normal`` (translation + rotation):
    1 / (1/m + (r x n) . I^-1 (r x n)). The dashpot must be sized with it, not with the whole body's mass,
    or an explicit dashpot on a body touching at several points becomes unstable."""
    rn = wp.cross(lever, normal)
    return 1.0 / (inv_mass + wp.dot(rn, inv_inertia_world * rn))


@wp.func
def cylinder_load_rate(cylinder_twist: wp.array(dtype=wp.spatial_vector), e: int, pin: wp.vec3, point: wp.vec3,
                       normal: wp.vec3, direction: wp.vec3, rate: wp.vec2):
    """A bucket contact's share of the cylinders' load response (rockrl.sim.excavator, "Relief valves"): its normal
    ``rate`` (spring k dt, dashpot c; N s/m, contact.normal_load_rate) times (n . u_i) (d . u_i) per cylinder i, u_i the
    velocity of ``point`` per unit speed of cylinder i from env e's twists (bucket_kinematics; angular, linear about
    the pin at ``pin``), d = ``direction``, the contact's force per unit repulsive normal force (n, plus the friction
    that follows the normal force: mu t on a sliding contact). Returned as (spring part, dashpot part) per cylinder,
    the layout of World.load_rate."""
    g = wp.vec3(0.0)
    for i in range(3):
        tw = cylinder_twist[3 * e + i]
        u = wp.spatial_bottom(tw) + wp.cross(wp.spatial_top(tw), point - pin)
        g[i] = wp.dot(normal, u) * wp.dot(direction, u)
    return wp.spatial_vector(rate[0] * g, rate[1] * g)


@wp.func
def force_direction(force: wp.vec3, normal_force: float, normal: wp.vec3):
    """A contact's force per unit repulsive normal force (cylinder_load_rate's direction); the normal without one."""
    if normal_force > 0.0:
        return force / normal_force
    return normal


@wp.struct
class MeshHit:
    hit: int
    normal: wp.vec3  # world, pushing the sphere away from the mesh surface
    overlap: float  # m
    point: wp.vec3  # world contact point on the mesh surface


@wp.struct
class BucketShape:
    """The bucket plates as the contact kernels see them, in the bucket frame (m). ``clearance``: per cell of a grid
    (edge 1 / inv_cell, first corner ``grid_origin``) over the cube about the bounding sphere, a lower bound of the
    distance from any point of the cell to the plates' surface (:func:`bucket_clearance_grid`), the broad phase
    that spares the grains in the bucket's sphere but away from its plates their mesh query; positive: the cell is
    outside the steel, and a grain there needs no signed query."""

    mesh: wp.uint64
    half_thickness: float
    bound_centre: wp.vec3
    bound_radius: float
    clearance: wp.array3d(dtype=float)
    grid_origin: wp.vec3
    inv_cell: float


@wp.func
def bucket_clearance(shape: BucketShape, local: wp.vec3, reach: float):
    """The broad phase of a sphere of ``reach`` (its radius + the plates' half thickness) against the bucket, at a
    centre of the bucket frame (m): a lower bound of its distance to the plates, so no contact where it exceeds the
    reach. Beyond the bounding sphere + reach 1e30; else the clearance grid's value, positive = outside the steel;
    -1 off the grid (no bound, the side of the steel unknown)."""
    if wp.length(local - shape.bound_centre) > shape.bound_radius + reach:
        return 1.0e30
    g = (local - shape.grid_origin) * shape.inv_cell
    ix, iy, iz = int(wp.floor(g[0])), int(wp.floor(g[1])), int(wp.floor(g[2]))
    if ix >= 0 and iy >= 0 and iz >= 0:
        if ix < shape.clearance.shape[0] and iy < shape.clearance.shape[1] and iz < shape.clearance.shape[2]:
            return shape.clearance[ix, iy, iz]
    return -1.0


@wp.func
def sphere_vs_bucket(shape: BucketShape, xform: wp.transform, centre: wp.vec3, radius: float,
                     half_thickness: float):
    """Closest-point contact of a sphere with the bucket plates (mesh surfaces of ``half_thickness``).

    The plates are closed slabs of steel (rockrl.sim.geometry): contact while the centre is within radius +
    half_thickness of their surface, normal from the closest surface point to the centre, reversed when the
    centre is inside a slab (winding-number sign), so a deep penetration is resolved outward. The bounding sphere
    and then the clearance grid reject a centre farther than that from every plate before the mesh query, which
    would find no surface point within reach there; where the grid says the centre is outside the steel, the
    closest-point query without the sign (its traversal is the signed query's): the same hit, to the bit.
    """
    h = MeshHit()
    h.hit = 0
    local = wp.transform_point(wp.transform_inverse(xform), centre)
    reach = radius + half_thickness
    clear = bucket_clearance(shape, local, reach)
    if clear > reach:
        return h
    # a cell of positive clearance lies wholly outside the steel: the closest point alone, without the signed
    # query's three ray casts through the whole mesh (the cost of a contact); else the signed query
    sign = float(1.0)
    if clear > 0.0:
        q = wp.mesh_query_point_no_sign(shape.mesh, local, reach)
    else:
        q = wp.mesh_query_point(shape.mesh, local, reach)
        sign = q.sign
    if q.result:
        closest = wp.mesh_eval_position(shape.mesh, q.face, q.u, q.v)
        d_vec = local - closest
        d = wp.length(d_vec)
        if d > 1.0e-9:
            # the plates are closed steel slabs: a centre that got inside one (sign < 0) is pushed back out
            # through the nearest face, never on through the plate
            n_local = d_vec / d
            overlap = reach - d
            if sign < 0.0:
                n_local = -n_local
                overlap = reach + d
            if overlap > 0.0:
                h.hit = 1
                h.normal = wp.transform_vector(xform, n_local)
                h.overlap = overlap
                h.point = wp.transform_point(xform, closest)
    return h


CLEARANCE_CELL = 0.04  # m, edge of a cell of the bucket's clearance grid (0.5 r of a default soil grain)
CLEARANCE_MARGIN = 0.3  # m, the grid's cube reaches this far beyond the bounding sphere: every reach below is covered
CLEARANCE_SLACK = 1.0e-4  # m, taken off each bound: float rounding of the distance at a cell centre is ~1e-6 m


@wp.kernel
def bucket_clearance_kernel(mesh: wp.uint64, origin: wp.vec3, cell: float, slack: float,
                            clearance: wp.array3d(dtype=float)):
    """Per cell: the distance from its centre to the plates' surface, less its half diagonal and ``slack``. The
    distance to a surface is 1-Lipschitz, so no point of the cell is nearer the surface than that. A positive value
    with the centre outside the steel says more: the cell, convex, holds no point of the surface, so all of it is
    outside. A cell whose centre is inside the steel gets -1 (no bound: sphere_vs_bucket makes the signed query); a
    plate is thinner than twice any reach, so no such cell had a bound above a reach to lose."""
    i, j, k = wp.tid()
    c = origin + cell * wp.vec3(float(i) + 0.5, float(j) + 0.5, float(k) + 0.5)
    q = wp.mesh_query_point(mesh, c, 1.0e6)  # signed: the ray-cast parity sphere_vs_bucket's signed query uses
    d = wp.length(c - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    bound = d - 0.5 * wp.sqrt(3.0) * cell - slack
    if q.sign < 0.0:
        bound = -1.0
    clearance[i, j, k] = bound


_CLEARANCE_GRIDS: dict = {}  # (vertices, faces, device, cell) -> grid: the worlds of one process share their bucket's


def bucket_clearance_grid(mesh: wp.Mesh, vertices: np.ndarray, faces: np.ndarray, bound_centre, bound_radius: float,
                          device, cell: float = CLEARANCE_CELL) -> tuple[wp.array, wp.vec3, float]:
    """The clearance grid of :class:`BucketShape` for ``mesh`` (built from ``vertices``, ``faces``, which key the
    cache) over the cube of half edge bound_radius + CLEARANCE_MARGIN about the bounding sphere's centre (bucket
    frame, m): (lower bounds of the distance to the surface per cell, the cube's first corner, 1 / cell). A centre
    outside the cube is left to the mesh query."""
    key = (np.asarray(vertices, np.float32).tobytes(), np.asarray(faces, np.int32).tobytes(), str(device), float(cell))
    if key in _CLEARANCE_GRIDS:
        return _CLEARANCE_GRIDS[key]
    half = float(bound_radius) + CLEARANCE_MARGIN
    n = int(math.ceil(2.0 * half / cell))
    origin = wp.vec3(*(np.asarray(bound_centre, dtype=float) - half))
    clearance = wp.empty((n, n, n), dtype=float, device=device)
    wp.launch(bucket_clearance_kernel, (n, n, n), inputs=[mesh.id, origin, float(cell), CLEARANCE_SLACK, clearance],
              device=device)
    _CLEARANCE_GRIDS[key] = clearance, origin, 1.0 / float(cell)
    return _CLEARANCE_GRIDS[key]


def make_bucket_shape(mesh: wp.Mesh, bucket, device) -> BucketShape:
    """The :class:`BucketShape` of ``bucket`` (rockrl.sim.geometry.make_bucket_mesh) and its warp ``mesh`` (which the
    caller keeps alive: the struct holds its id)."""
    shape = BucketShape()
    shape.mesh = mesh.id
    shape.half_thickness = 0.5 * float(bucket.thickness)
    shape.bound_centre = wp.vec3(*np.asarray(bucket.bounding_sphere_centre, dtype=float))
    shape.bound_radius = float(bucket.bounding_sphere_radius)
    shape.clearance, shape.grid_origin, shape.inv_cell = bucket_clearance_grid(
        mesh, bucket.vertices, bucket.faces, bucket.bounding_sphere_centre, shape.bound_radius, device)
    return shape


# --------------------------------------------------------------------------------------------------
# kernel arguments (World builds one of each over its arrays, which stay in place)
# --------------------------------------------------------------------------------------------------
@wp.struct
class MachineState:
    """Per env, the machine (exc.ExcavatorModel's linkage on its track springs) over a control step: cylinder
    strokes ``q`` (m, at the step's end), ``q_start`` (at its start), ``q_cur`` (this substep); ``q_speed`` the
    step's mean executed speed and ``cylinder_speed`` this substep's (m/s); ``cylinder_force_kN`` the step's mean load
    (capped at the relief limits); the body's heave, pitch, roll ``base_u`` (m, rad, rad; absolute) and their rates
    ``base_u_dot``, ``pitch_roll`` (rad, from the reference tilt) and ``base_heave`` (m); the sums of the substeps'
    bucket load ``bucket_force_sum`` (N) / ``bucket_moment_sum`` (N m); and the observed ``bucket_wrench_mean``
    (base frame), ``bucket_centre_base`` and ``rock_pos_base`` (m, base frame)."""

    q: wp.array(dtype=wp.vec3)
    q_start: wp.array(dtype=wp.vec3)
    q_cur: wp.array(dtype=wp.vec3)
    q_speed: wp.array(dtype=wp.vec3)
    cylinder_speed: wp.array(dtype=wp.vec3)
    cylinder_force_kN: wp.array(dtype=wp.vec3)
    base_u: wp.array(dtype=wp.vec3)
    base_u_dot: wp.array(dtype=wp.vec3)
    pitch_roll: wp.array(dtype=wp.vec2)
    base_heave: wp.array(dtype=float)
    bucket_force_sum: wp.array(dtype=wp.vec3)
    bucket_moment_sum: wp.array(dtype=wp.vec3)
    bucket_wrench_mean: wp.array(dtype=wp.spatial_vector)
    bucket_centre_base: wp.array(dtype=wp.vec3)
    rock_pos_base: wp.array(dtype=wp.vec3)


@wp.struct
class BucketMotion:
    """Per env, the bucket at this substep, world frame: ``xform`` its pose (translation at the pin), ``lin_vel`` the
    pin's velocity (m/s) and ``ang_vel`` (rad/s), by finite difference over the substep."""

    xform: wp.array(dtype=wp.transform)
    lin_vel: wp.array(dtype=wp.vec3)
    ang_vel: wp.array(dtype=wp.vec3)


@wp.struct
class BucketLoad:
    """Per env, the contacts' load on the bucket in a substep, world frame: ``force`` (N) and ``moment`` about the pin
    (N m), and ``load_rate`` (N s/m per cylinder, spring part then dashpot part: the load's response to each
    cylinder's speed) through ``cylinder_twist`` (3 per env: the bucket's twist per unit speed of each cylinder,
    about the pin). With ``cross_sweeps`` > 0 (sim.contact.relief_cross_sweeps) also ``cross_spring`` /
    ``cross_damper`` (N s/m, [i, j]: cylinder i's load per unit speed of cylinder j, add_cylinder_load_response), which
    the relief solve reads with that many sweeps; 0: not summed (one-element placeholders). bucket_kinematics reads and
    clears force, moment, load_rate and the cross responses."""

    force: wp.array(dtype=wp.vec3)
    moment: wp.array(dtype=wp.vec3)
    cylinder_twist: wp.array(dtype=wp.spatial_vector)
    load_rate: wp.array(dtype=wp.spatial_vector)
    cross_sweeps: int
    cross_spring: wp.array(dtype=wp.mat33)
    cross_damper: wp.array(dtype=wp.mat33)


@wp.func
def add_cylinder_load_response(load: BucketLoad, e: int, pin: wp.vec3, point: wp.vec3, normal: wp.vec3,
                               direction: wp.vec3, rate: wp.vec2):
    """A bucket contact's share of the relief valves' load response, added to ``load``: to ``load_rate`` its share of
    each cylinder's response to its own speed (cylinder_load_rate), and, where ``load.cross_sweeps`` > 0, to
    ``cross_spring`` / ``cross_damper`` (N s/m) its share of every cylinder's response to every cylinder's speed,
    rate (d . u_i) (n . u_j) for load i and speed j. Why the cross part: one cylinder's motion presses the bucket's
    contacts and so loads the others within the substep; a valve solved with its own response alone meets that load a
    substep late (a cylinder held at relief read 12 x its setting for a substep while another curled the bucket into
    the ground: tests/test_world.py). The cross part recomputes the u_i that cylinder_load_rate uses, so the default
    (off) path keeps its arithmetic, hence its bits."""
    wp.atomic_add(load.load_rate, e, cylinder_load_rate(load.cylinder_twist, e, pin, point, normal, direction, rate))
    if load.cross_sweeps > 0:
        a = wp.vec3(0.0)
        b = wp.vec3(0.0)
        for i in range(3):
            tw = load.cylinder_twist[3 * e + i]
            u = wp.spatial_bottom(tw) + wp.cross(wp.spatial_top(tw), point - pin)
            a[i] = wp.dot(direction, u)
            b[i] = wp.dot(normal, u)
        m = wp.outer(a, b)
        wp.atomic_add(load.cross_spring, e, m * rate[0])
        wp.atomic_add(load.cross_damper, e, m * rate[1])


@wp.struct
class RockBodies:
    """Per env, the rigid rock: CoM ``pos`` (m), ``rot``, ``vel`` (m/s), ``omega`` (rad/s), ``mass`` (kg) and
    ``inv_mass``, ``inertia_body`` / ``inv_inertia_body`` (body frame, kg m^2), ``inv_inertia_world`` (refreshed by
    rock_integrate), ``bound_radius`` (m, its clump about the CoM), ``geometry`` (its rock library index), and the
    ``force`` (N) / ``torque`` (N m) the contacts sum."""

    pos: wp.array(dtype=wp.vec3)
    rot: wp.array(dtype=wp.quat)
    vel: wp.array(dtype=wp.vec3)
    omega: wp.array(dtype=wp.vec3)
    mass: wp.array(dtype=float)
    inv_mass: wp.array(dtype=float)
    inertia_body: wp.array(dtype=wp.mat33)
    inv_inertia_body: wp.array(dtype=wp.mat33)
    inv_inertia_world: wp.array(dtype=wp.mat33)
    bound_radius: wp.array(dtype=float)
    geometry: wp.array(dtype=wp.int32)
    force: wp.array(dtype=wp.vec3)
    torque: wp.array(dtype=wp.vec3)


@wp.struct
class RockSpheres:
    """The rocks' clump spheres, ``per_env`` per env (radius 0: padding): ``local`` centre in the rock's body frame,
    ``pos`` / ``vel`` in the world at this substep (m, m/s), ``radius`` (m)."""

    per_env: int
    local: wp.array(dtype=wp.vec3)
    pos: wp.array(dtype=wp.vec3)
    vel: wp.array(dtype=wp.vec3)
    radius: wp.array(dtype=float)


@wp.struct
class RockContactHistory:
    """Per clump sphere, the tangential and rolling springs of its contact with the bucket (``bucket_t`` m,
    ``bucket_r`` rad) and, NUM_PLANES per sphere, with the bed box's planes (``planes_t``, ``planes_r``)."""

    bucket_t: wp.array(dtype=wp.vec3)
    bucket_r: wp.array(dtype=wp.vec3)
    planes_t: wp.array(dtype=wp.vec3)
    planes_r: wp.array(dtype=wp.vec3)


@wp.struct
class ResetInputs:
    """Per env, what a masked reset (``mask`` 1) starts from: the rock's library ``geometry``, ``density`` (kg/m^3),
    ``rock_xy`` (m) and ``rock_rot``, the cylinder strokes ``q0`` (m)."""

    mask: wp.array(dtype=wp.int32)
    geometry: wp.array(dtype=wp.int32)
    density: wp.array(dtype=float)
    rock_xy: wp.array(dtype=wp.vec2)
    rock_rot: wp.array(dtype=wp.quat)
    q0: wp.array(dtype=wp.vec3)


@wp.struct
class RockLibrary:
    """The rock shapes, G of them padded to S spheres each (radius 0): sphere centres ``sphere_local`` (m, body frame)
    and ``sphere_radius`` (G * S), per shape its ``volume`` (m^3), ``inertia_unit`` (kg m^2 per kg/m^3 of density) and
    ``bound_radius`` (m)."""

    sphere_local: wp.array(dtype=wp.vec3)
    sphere_radius: wp.array(dtype=float)
    volume: wp.array(dtype=float)
    inertia_unit: wp.array(dtype=wp.mat33)
    bound_radius: wp.array(dtype=float)


# --------------------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------------------


@wp.kernel
def bucket_kinematics(model: exc.ExcavatorModel, machine: MachineState, q_speed_cmd: wp.array(dtype=wp.vec3),
                      pivot: wp.vec3, load: BucketLoad, motion: BucketMotion, dt: float):
    """Advance the cylinders and the machine body one substep ``dt`` (s) and pose the bucket (world frame), velocity
    over the substep.

    The cylinders execute the commanded speeds ``q_speed_cmd`` (m/s) unless a relief valve opens (exc.actuate): from
    the load of the last substep (link gravity + the contact wrench on the bucket), that load's response
    ``load.load_rate`` to each cylinder's own speed (N s/m per cylinder, spring part then dashpot part, summed by the
    contact kernels) and the speed it was met at (``machine.cylinder_speed``, this substep's executed speed on
    return), each cylinder's speed is solved so that its load stays on its valve's characteristic, at most the relief
    setting: a kinematic bucket cannot crush what it presses against the rigid ground with more than the hydraulics
    hold. The same load moves the machine body on its track springs (heave, pitch, roll: exc.base_state_step), which
    carries the bucket, about ``pivot`` (the ground point under the swing pin). ``load.cylinder_twist`` (3 per env,
    world frame, about the pin): the bucket's twist per unit speed of each cylinder at the new pose, for the contacts'
    ``load_rate``.
    """
    e = wp.tid()
    tilt = tilt_rotation(machine.pitch_roll[e])
    pivot_old = pivot + wp.vec3(0.0, 0.0, machine.base_heave[e])
    f = wp.quat_rotate_inv(tilt, load.force[e])
    mom = wp.quat_rotate_inv(tilt, load.moment[e])
    machine.bucket_force_sum[e] = machine.bucket_force_sum[e] + load.force[e]
    machine.bucket_moment_sum[e] = machine.bucket_moment_sum[e] + load.moment[e]
    load.force[e] = wp.vec3(0.0)
    load.moment[e] = wp.vec3(0.0)
    rate = load.load_rate[e]
    load.load_rate[e] = wp.spatial_vector()
    cross_k = wp.mat33(0.0)
    cross_c = wp.mat33(0.0)
    if load.cross_sweeps > 0:
        cross_k = load.cross_spring[e] * 1.0e-3
        cross_c = load.cross_damper[e] * 1.0e-3
        load.cross_spring[e] = wp.mat33(0.0)
        load.cross_damper[e] = wp.mat33(0.0)
    qp = machine.q_cur[e]
    load_kN = exc.cylinder_forces_kN(model, qp, f, mom)
    res = exc.actuate(model, qp, q_speed_cmd[e], load_kN, wp.spatial_top(rate) * 1.0e-3,
                      wp.spatial_bottom(rate) * 1.0e-3, machine.cylinder_speed[e], dt, cross_k, cross_c,
                      load.cross_sweeps)
    qs = res.q
    machine.q_cur[e] = qs
    machine.cylinder_speed[e] = res.q_speed
    # machine body: heave, pitch, roll under the same load
    st = exc.base_state_step(model, exc.support_loads(model, qp, f, mom), machine.base_u[e], machine.base_u_dot[e], dt)
    un = wp.spatial_top(st)
    machine.base_u[e] = un
    machine.base_u_dot[e] = wp.spatial_bottom(st)
    pr = wp.vec2(un[1] - model.tilt_reference[0], un[2] - model.tilt_reference[1])
    machine.pitch_roll[e] = pr
    heave = un[0] - model.heave_reference
    machine.base_heave[e] = heave
    tilt_new = tilt_rotation(pr)
    pivot_new = pivot + wp.vec3(0.0, 0.0, heave)
    pose = exc.bucket_pose(model, qs)
    pose_prev = exc.bucket_pose(model, qp)
    p = base_to_world(tilt_new, pivot_new, wp.transform_get_translation(pose))
    p_prev = base_to_world(tilt, pivot_old, wp.transform_get_translation(pose_prev))
    rot = tilt_new * wp.transform_get_rotation(pose)
    motion.xform[e] = wp.transform(p, rot)
    motion.lin_vel[e] = (p - p_prev) / dt
    # small-angle log map of the relative world rotation over one substep: omega = 2 vec(dq) / dt
    rel = rot * wp.quat_inverse(tilt * wp.transform_get_rotation(pose_prev))
    sgn = float(1.0)
    if rel[3] < 0.0:
        sgn = -1.0
    motion.ang_vel[e] = wp.vec3(rel[0], rel[1], rel[2]) * (2.0 * sgn / dt)
    jac = exc.bucket_jacobian(model, qs)
    for i in range(3):
        w_i = wp.quat_rotate(tilt_new, wp.vec3(0.0, jac[2, i], 0.0))
        v_i = wp.quat_rotate(tilt_new, wp.vec3(jac[0, i], 0.0, jac[1, i]))
        load.cylinder_twist[3 * e + i] = wp.spatial_vector(w_i, v_i)


@wp.kernel
def rock_spheres_to_world(rock: RockBodies, spheres: RockSpheres):
    """World centre and velocity of every clump sphere from its rock's state."""
    i = wp.tid()
    e = i // spheres.per_env
    arm = wp.quat_rotate(rock.rot[e], spheres.local[i])
    spheres.pos[i] = rock.pos[e] + arm
    spheres.vel[i] = rock.vel[e] + wp.cross(rock.omega[e], arm)


@wp.kernel
def body_wake_zones(motion: BucketMotion, bucket_box_centre: wp.vec3, bucket_box_half: wp.vec3, rock: RockBodies,
                    margin: float, zones: WakeZones):
    """sim.sleep: per env, boxes that hold every grain centre soil_body_contacts can touch, less the grain's radius
    (bucket: the plates' box in the bucket frame + their half thickness; rock: the cube around its clump's bounding
    sphere), widened by ``margin`` (m). SoilDEM keeps every grain overlapping one awake, so a body never pushes a
    sleeping grain."""
    e = wp.tid()
    xf = motion.xform[e]
    zones.frame[2 * e] = wp.transform(wp.transform_point(xf, bucket_box_centre), wp.transform_get_rotation(xf))
    zones.half[2 * e] = bucket_box_half + wp.vec3(margin)
    zones.frame[2 * e + 1] = wp.transform(rock.pos[e], wp.quat_identity())
    zones.half[2 * e + 1] = wp.vec3(rock.bound_radius[e] + margin)


def _soil_body_broadphase_kernel(awake_list: bool):
    """soil_body_broadphase; ``awake_list`` (sim.sleep on): thread k < awake_count[0] takes the awake grain
    ``awake_ids[k]`` (SoilDEM's partition, which retired the sleepers' body histories), the other threads exit;
    else thread i takes grain i."""

    @wp.kernel
    def soil_body_broadphase(grains: Grains, sleep: SleepState, bucket: BucketShape, motion: BucketMotion,
                             rock: RockBodies, hist: BodyHistories, body_ids: wp.array(dtype=wp.int32),
                             body_count: wp.array(dtype=wp.int32)):
        """The broad phase of the soil-body contacts, a light kernel over every awake grain: one within reach of the
        bucket's plates (its bounding sphere, then the clearance grid: sphere_vs_bucket's own tests) or inside the
        rock clump's bounding sphere (+ its radius, soil_body_contacts' test) is appended to ``body_ids`` (count
        ``body_count[0]``, zeroed before), the list soil_body_contacts runs over; one away from both touches neither
        body, so its body histories are retired here, as soil_body_contacts would have. The list's order is the
        order of the atomic appends: grain index order on the CPU (one thread), any on a GPU, where the per-env
        force sums already add in any order."""
        i = wp.tid()
        if wp.static(awake_list):
            if i >= sleep.awake_count[0]:
                return  # a sleeper: out of both bodies' reach, its histories retired by SoilDEM's partition
            i = sleep.awake_ids[i]
        if grains.inv_mass[i] <= 0.0:
            return
        e = i // grains.particles_per_env
        x = grains.pos[i]
        r = grains.radius[i]
        local = wp.transform_point(wp.transform_inverse(motion.xform[e]), x)
        reach = r + bucket.half_thickness
        near = bucket_clearance(bucket, local, reach) <= reach  # sphere_vs_bucket's own broad phase
        if not near:
            near = wp.length(x - rock.pos[e]) <= rock.bound_radius[e] + r
        if near:
            body_ids[wp.atomic_add(body_count, 0, 1)] = i
        else:
            retire_body_histories(hist, i)

    return soil_body_broadphase


# keyed by SoilDEM.awake_list
SOIL_BODY_BROADPHASE_KERNELS = {a: _soil_body_broadphase_kernel(bool(a)) for a in (0, 1)}


def _soil_body_contacts_kernel(implicit: bool):
    """soil_body_contacts for one damping mode (sim.contact_damping), fixed at compile time as the soil force
    kernel is (rockrl.sim.dem.SOIL_FORCES_KERNELS): the explicit default does not carry the implicit registers.
    Thread k < body_count[0] takes the grain ``body_ids[k]`` of soil_body_broadphase's list (the grains that may
    touch a body), the other threads exit: the heavy contact path runs in warps of grains near a body only."""

    @wp.kernel
    def soil_body_contacts(
        grains: Grains,
        dashpots: ImplicitDashpots,
        bucket: BucketShape,
        motion: BucketMotion,
        load: BucketLoad,
        soil_bucket: ContactMaterial,
        rock: RockBodies,
        spheres: RockSpheres,
        soil_rock: ContactMaterial,
        rock_soil_friction_scale: wp.array(dtype=float),
        hist: BodyHistories,
        body_ids: wp.array(dtype=wp.int32),
        body_count: wp.array(dtype=wp.int32),
        dt: float,
    ):
        """Soil particle vs the bucket plates and vs the rock clump (deepest sphere), both two-way, over ``dt`` (s).
        ``hist.active``: bits BODY_HIST_BUCKET / BODY_HIST_ROCK set = that history may be non-zero, clear = it is
        zero (a grain away from the bucket and rock costs no history traffic). ``rock_soil_friction_scale``: per-env
        multiplier of soil_rock's friction. With implicit damping these contacts join the grain's implicit dashpots
        (their diagonal damping added to ``dashpots`` after SoilDEM.compute_forces wrote the soil's, zeta' as in the
        soil kernel)."""
        k_list = wp.tid()
        if k_list >= body_count[0]:
            return
        i = body_ids[k_list]
        e = i // grains.particles_per_env
        x = grains.pos[i]
        r = grains.radius[i]
        inv_m_p = grains.inv_mass[i]
        m_p = 1.0 / inv_m_p
        w_i = grains.omega[i]
        was = hist.active[i]
        now = int(0)

        # ---- bucket (kinematic: infinite mass, reaction summed into the bucket wrench about the pin)
        xf = motion.xform[e]
        hit = sphere_vs_bucket(bucket, xf, x, r, bucket.half_thickness)
        if hit.hit == 1:
            pin = wp.transform_get_translation(xf)
            v_tool = motion.lin_vel[e] + wp.cross(motion.ang_vel[e], hit.point - pin)
            arm = r - 0.5 * hit.overlap
            v_self = grains.vel[i] + wp.cross(w_i, -arm * hit.normal)
            mat_b = soil_bucket
            if wp.static(implicit):
                mat_b, rates = implicit_contact(soil_bucket, m_p, 2.0, dt, hit.overlap, arm, r)  # bucket: a fixed wall
                dashpots.damp_lin[i] = dashpots.damp_lin[i] + rates[0]
                dashpots.damp_ang[i] = dashpots.damp_ang[i] + rates[1]
            t_spring, r_spring = active_history(was & BODY_HIST_BUCKET, hist.bucket_t, hist.bucket_r, i)
            w = sphere_contact_wrench(mat_b, hit.normal, hit.overlap, arm, v_self - v_tool,
                                      w_i - motion.ang_vel[e], r, m_p, t_spring, r_spring, dt)
            wp.atomic_add(grains.force, i, w.force)
            wp.atomic_add(grains.torque, i, w.torque)
            rolling = w.torque - wp.cross(-arm * hit.normal, w.force)  # reaction of the rolling resistance
            wp.atomic_add(load.force, e, -w.force)
            wp.atomic_add(load.moment, e, wp.cross(hit.point - pin, -w.force) - rolling)
            add_cylinder_load_response(load, e, pin, hit.point, hit.normal,
                                       force_direction(w.force, w.normal_force, hit.normal),
                                       normal_load_rate(mat_b, hit.overlap, m_p, dt))
            hist.bucket_t[i] = w.tangential_spring
            hist.bucket_r[i] = w.rolling_spring
            now = BODY_HIST_BUCKET
        else:
            retire_history(was & BODY_HIST_BUCKET, hist.bucket_t, hist.bucket_r, i)

        # ---- rock clump: the deepest overlapping sphere only (overlapping clump spheres must not add up
        # their stiffness), one history slot per particle
        com = rock.pos[e]
        best = int(-1)  # stays -1 beyond the clump's bounding sphere
        best_overlap = float(-1.0e9)
        if wp.length(x - com) <= rock.bound_radius[e] + r:
            for k in range(spheres.per_env):
                s = e * spheres.per_env + k
                rs = spheres.radius[s]
                if rs > 0.0:
                    ov = r + rs - wp.length(x - spheres.pos[s])
                    if ov > best_overlap:
                        best_overlap = ov
                        best = s
        if best < 0 or best_overlap <= -soil_rock.cohesion_gap or (best_overlap <= 0.0 and soil_rock.cohesion_force <= 0.0):
            retire_history(was & BODY_HIST_ROCK, hist.rock_t, hist.rock_r, i)
            hist.active[i] = now
            return
        d_vec = x - spheres.pos[best]
        d = wp.length(d_vec)
        if d < 1.0e-9:
            hist.active[i] = now | (was & BODY_HIST_ROCK)  # degenerate: the rock history is kept as it is
            return
        n = d_vec / d
        rs = spheres.radius[best]
        arm = r - 0.5 * best_overlap
        contact_pt = x - arm * n
        v_self = grains.vel[i] + wp.cross(w_i, -arm * n)
        v_rock = spheres.vel[best] + wp.cross(rock.omega[e], contact_pt - spheres.pos[best])
        m_eff = m_p
        if rock.inv_mass[e] > 0.0:
            m_rock = rigid_point_mass(rock.inv_mass[e], rock.inv_inertia_world[e], contact_pt - com, n)
            m_eff = 1.0 / (inv_m_p + 1.0 / m_rock)
        r_eff = r * rs / (r + rs)
        soil_rock_env = scaled_material(soil_rock, rock_soil_friction_scale[e], 1.0)  # per-env (randomisation)
        if wp.static(implicit):
            soil_rock_env, rates = implicit_contact(soil_rock_env, m_eff, implicit_beta(inv_m_p, 1.0 / m_eff - inv_m_p),
                                                    dt, best_overlap, arm, r_eff)
            dashpots.damp_lin[i] = dashpots.damp_lin[i] + rates[0]
            dashpots.damp_ang[i] = dashpots.damp_ang[i] + rates[1]
        t_spring, r_spring = active_history(was & BODY_HIST_ROCK, hist.rock_t, hist.rock_r, i)
        w = sphere_contact_wrench(soil_rock_env, n, best_overlap, arm, v_self - v_rock, w_i - rock.omega[e],
                                  r_eff, m_eff, t_spring, r_spring, dt)
        wp.atomic_add(grains.force, i, w.force)
        wp.atomic_add(grains.torque, i, w.torque)
        rolling = w.torque - wp.cross(-arm * n, w.force)  # rolling-resistance torque: its reaction acts on the rock
        wp.atomic_add(rock.force, e, -w.force)
        wp.atomic_add(rock.torque, e, wp.cross(contact_pt - com, -w.force) - rolling)
        hist.rock_t[i] = w.tangential_spring
        hist.rock_r[i] = w.rolling_spring
        hist.active[i] = now | BODY_HIST_ROCK

    return soil_body_contacts


# keyed by SoilDEM.implicit_damping
SOIL_BODY_CONTACTS_KERNELS = {m: _soil_body_contacts_kernel(bool(m)) for m in (0, 1)}


@wp.kernel
def rock_contacts(
    spheres: RockSpheres,
    rock: RockBodies,
    bucket: BucketShape,
    rock_bucket_margin: float,
    motion: BucketMotion,
    rock_bucket: ContactMaterial,
    rock_steel_friction_scale: wp.array(dtype=float),
    box: BedBox,
    rock_ground: ContactMaterial,
    hist: RockContactHistory,
    load: BucketLoad,
    bucket_weight: float,
    rock_flags: wp.array(dtype=wp.int32),
    dt: float,
):
    """Rock clump spheres vs the bucket plates (their thickness grown by ``rock_bucket_margin``, m) and the rigid bed
    box, over the rock's step ``dt`` (s). Rolling resistance stands in for the corners the clump rounds off (a clump
    of spheres would otherwise roll like a ball). ``rock_steel_friction_scale``: per-env multiplier of rock_bucket's
    friction. ``bucket_weight``: the share of the soil substep this rock substep covers (1 / rock_substeps), so the
    bucket's load is the mean. ``rock_flags`` (per env, OR-ed; rock_health merges and clears them once per control
    step): ROCK_THROUGH_BUCKET where a sphere's centre is inside the steel, ROCK_BELOW_BED where it is below the bed
    bottom."""
    s = wp.tid()
    rs = spheres.radius[s]
    if rs <= 0.0:
        return
    e = s // spheres.per_env
    x = spheres.pos[s]
    com = rock.pos[e]
    inv_m = rock.inv_mass[e]
    inv_I = rock.inv_inertia_world[e]
    w_rock = rock.omega[e]
    zero = wp.vec3(0.0)

    if x[2] < box.z_bottom:
        wp.atomic_or(rock_flags, e, ROCK_BELOW_BED)
    xf = motion.xform[e]
    hit = sphere_vs_bucket(bucket, xf, x, rs, bucket.half_thickness + rock_bucket_margin)
    if hit.hit == 1:
        # overlap = reach + d only where the signed query put the centre inside the steel, else reach - d
        if hit.overlap > rs + bucket.half_thickness + rock_bucket_margin:
            wp.atomic_or(rock_flags, e, ROCK_THROUGH_BUCKET)
        pin = wp.transform_get_translation(xf)
        v_tool = motion.lin_vel[e] + wp.cross(motion.ang_vel[e], hit.point - pin)
        v_self = spheres.vel[s] + wp.cross(w_rock, hit.point - x)
        arm = rs - 0.5 * hit.overlap
        m = rigid_point_mass(inv_m, inv_I, hit.point - com, hit.normal)
        rock_bucket_env = scaled_material(rock_bucket, rock_steel_friction_scale[e], 1.0)  # per-env (randomisation)
        w = sphere_contact_wrench(rock_bucket_env, hit.normal, hit.overlap, arm, v_self - v_tool,
                                  w_rock - motion.ang_vel[e], rs, m, hist.bucket_t[s], hist.bucket_r[s], dt)
        rolling = w.torque - wp.cross(-arm * hit.normal, w.force)
        wp.atomic_add(rock.force, e, w.force)
        wp.atomic_add(rock.torque, e, wp.cross(hit.point - com, w.force) + rolling)
        wp.atomic_add(load.force, e, -w.force * bucket_weight)
        wp.atomic_add(load.moment, e, (wp.cross(hit.point - pin, -w.force) - rolling) * bucket_weight)
        # the bucket moves over the whole soil substep (dt / bucket_weight); this rock substep's share of S_i
        add_cylinder_load_response(load, e, pin, hit.point, hit.normal,
                                   force_direction(w.force, w.normal_force, hit.normal),
                                   normal_load_rate(rock_bucket_env, hit.overlap, m, dt / bucket_weight) * bucket_weight)
        hist.bucket_t[s] = w.tangential_spring
        hist.bucket_r[s] = w.rolling_spring
    else:
        hist.bucket_t[s] = zero
        hist.bucket_r[s] = zero

    for k in range(NUM_PLANES):
        slot = s * NUM_PLANES + k
        n, dist = bed_plane(box, x, k)
        ov = rs - dist
        if ov > 0.0:
            arm = rs - 0.5 * ov
            pt = x - arm * n
            v_self = spheres.vel[s] + wp.cross(w_rock, pt - x)
            m = rigid_point_mass(inv_m, inv_I, pt - com, n)
            w = sphere_contact_wrench(rock_ground, n, ov, arm, v_self, w_rock, rs, m, hist.planes_t[slot],
                                      hist.planes_r[slot], dt)
            rolling = w.torque - wp.cross(-arm * n, w.force)
            wp.atomic_add(rock.force, e, w.force)
            wp.atomic_add(rock.torque, e, wp.cross(pt - com, w.force) + rolling)
            hist.planes_t[slot] = w.tangential_spring
            hist.planes_r[slot] = w.rolling_spring
        else:
            hist.planes_t[slot] = zero
            hist.planes_r[slot] = zero


@wp.kernel
def bucket_floor_contacts(
    verts_per_env: int,
    probe_local: wp.array(dtype=wp.vec3),
    probe_stiffness: float,
    probe_damping: float,
    z_floor: float,
    motion: BucketMotion,
    load: BucketLoad,
    probe_rate: wp.vec2,
):
    """The rigid ground under the bed (at ``z_floor``, m) pushes back on bucket probe points (``probe_local``, bucket
    frame; penalty ``probe_stiffness`` N/m and ``probe_damping`` N s/m each, no friction); ``probe_rate`` (N s/m): a
    pressed probe's (k dt, c), its share of the relief valves' load response (cylinder_load_rate)."""
    i = wp.tid()
    e = i // verts_per_env
    v = i - e * verts_per_env
    xf = motion.xform[e]
    p = wp.transform_point(xf, probe_local[v])
    pen = z_floor - p[2]
    if pen > 0.0:
        pin = wp.transform_get_translation(xf)
        vz = (motion.lin_vel[e] + wp.cross(motion.ang_vel[e], p - pin))[2]
        fz = wp.max(probe_stiffness * pen - probe_damping * vz, 0.0)
        f = wp.vec3(0.0, 0.0, fz)
        wp.atomic_add(load.force, e, f)
        wp.atomic_add(load.moment, e, wp.cross(p - pin, f))
        up = wp.vec3(0.0, 0.0, 1.0)  # frictionless: the force is normal
        add_cylinder_load_response(load, e, pin, p, up, up, probe_rate)


@wp.kernel
def rock_integrate(rock: RockBodies, carry: int, carry_force: wp.array(dtype=wp.vec3),
                   carry_torque: wp.array(dtype=wp.vec3), gravity: wp.vec3, dt: float):
    """Semi-implicit Euler over ``dt`` (s) for the rock with the gyroscopic term; quaternion update, renormalised.
    Refreshes the world-frame inverse inertia that the contact kernels of the next substep use. The force
    accumulators restart at zero, or with ``carry`` at ``carry_force/torque`` (the soil's push, held over the rock
    substeps of one soil substep). ``gravity`` (m/s^2): the soil's (sim.gravity)."""
    e = wp.tid()
    m = rock.mass[e]
    if m > 0.0:
        v = rock.vel[e] + (rock.force[e] / m + gravity) * dt
        rot = rock.rot[e]
        R = wp.quat_to_matrix(rot)
        I_world = R * rock.inertia_body[e] * wp.transpose(R)
        w = rock.omega[e]
        w = w + rock.inv_inertia_world[e] * (rock.torque[e] - wp.cross(w, I_world * w)) * dt
        x = rock.pos[e] + v * dt
        dq = wp.quat(w[0], w[1], w[2], 0.0) * rot * (0.5 * dt)
        rot = wp.normalize(rot + dq)
        rock.pos[e] = x
        rock.vel[e] = v
        rock.omega[e] = w
        rock.rot[e] = rot
        rock.inv_inertia_world[e] = world_inverse_inertia(rot, rock.inv_inertia_body[e])
    if carry != 0:
        rock.force[e] = carry_force[e]
        rock.torque[e] = carry_torque[e]
    else:
        rock.force[e] = wp.vec3(0.0)
        rock.torque[e] = wp.vec3(0.0)


@wp.kernel
def excavator_control_begin(machine: MachineState, load: BucketLoad):
    """Start of a control step: remember q, start the wrench sums (the speeds are limited per substep).

    The previous step's last substep load is still in ``load.force/moment`` (the first substep's relief check
    reads it) and that substep adds it to the sums: they start at its negative, so the step's mean wrench covers
    this step's substeps only (it counted n + 1 loads over n before: +1/n, 3.6 % at 28 substeps)."""
    e = wp.tid()
    machine.q_start[e] = machine.q[e]
    machine.q_cur[e] = machine.q[e]
    machine.bucket_force_sum[e] = -load.force[e]
    machine.bucket_moment_sum[e] = -load.moment[e]


@wp.kernel
def excavator_control_end(model: exc.ExcavatorModel, machine: MachineState, load: BucketLoad, rock: RockBodies,
                          substeps: int, control_dt: float, pivot: wp.vec3, cavity_centre_local: wp.vec3):
    """End of the control step (``substeps`` substeps, ``control_dt`` s): joint positions, cylinder forces from the
    mean contact wrench on the bucket, and the base-frame positions the policy observes (the tilt is the body's,
    bucket_kinematics; ``cavity_centre_local``: the bucket's cavity centre, bucket frame)."""
    e = wp.tid()
    qn = machine.q_cur[e]
    machine.q[e] = qn
    machine.q_speed[e] = (qn - machine.q_start[e]) / control_dt  # executed speed, mean over the step
    inv_n = 1.0 / float(substeps)
    # mean contact wrench over the substeps (the last substep's is still in the instantaneous arrays),
    # in the base frame of the tilted machine (the linkage lives in that frame)
    tilt_old = tilt_rotation(machine.pitch_roll[e])
    f = wp.quat_rotate_inv(tilt_old, (machine.bucket_force_sum[e] + load.force[e]) * inv_n)
    mom = wp.quat_rotate_inv(tilt_old, (machine.bucket_moment_sum[e] + load.moment[e]) * inv_n)
    machine.bucket_wrench_mean[e] = wp.spatial_vector(f, mom)
    # the cylinders hold at most their relief pressure: the reported (observed) force is capped there
    cyl = exc.cylinder_forces_kN(model, qn, f, mom)
    machine.cylinder_force_kN[e] = wp.vec3(
        wp.clamp(cyl[0], -model.pull_limit_kN[0], model.push_limit_kN[0]),
        wp.clamp(cyl[1], -model.pull_limit_kN[1], model.push_limit_kN[1]),
        wp.clamp(cyl[2], -model.pull_limit_kN[2], model.push_limit_kN[2]))
    pose = exc.bucket_pose(model, qn)
    machine.bucket_centre_base[e] = wp.transform_point(pose, cavity_centre_local)
    machine.rock_pos_base[e] = world_to_base(tilt_old, pivot + wp.vec3(0.0, 0.0, machine.base_heave[e]), rock.pos[e])


@wp.kernel
def reset_envs(
    model: exc.ExcavatorModel,
    reset: ResetInputs,
    library: RockLibrary,
    drop_height: float,
    surface_z: float,
    pivot: wp.vec3,
    cavity_centre_local: wp.vec3,
    # state to overwrite
    rock: RockBodies,
    spheres: RockSpheres,
    rock_hist: RockContactHistory,
    machine: MachineState,
    load: BucketLoad,
    episode_flags: wp.array(dtype=wp.int32),
):
    """Masked reset: new rock (shape, density, pose: lowest point ``drop_height`` (m) above the soil surface at
    ``surface_z``), manipulator at q0, machine body at rest in its static equilibrium for q0 (unloaded). The soil is
    restored separately from the bed bank."""
    e = wp.tid()
    if reset.mask[e] == 0:
        return
    g = reset.geometry[e]
    rot = reset.rock_rot[e]
    lowest = float(1.0e9)
    for k in range(spheres.per_env):
        src = g * spheres.per_env + k
        dst = e * spheres.per_env + k
        spheres.local[dst] = library.sphere_local[src]
        spheres.radius[dst] = library.sphere_radius[src]
        rock_hist.bucket_t[dst] = wp.vec3(0.0)
        rock_hist.bucket_r[dst] = wp.vec3(0.0)
        for p in range(NUM_PLANES):
            rock_hist.planes_t[dst * NUM_PLANES + p] = wp.vec3(0.0)
            rock_hist.planes_r[dst * NUM_PLANES + p] = wp.vec3(0.0)
        if library.sphere_radius[src] > 0.0:
            z = wp.quat_rotate(rot, library.sphere_local[src])[2] - library.sphere_radius[src]
            lowest = wp.min(lowest, z)
    density = reset.density[e]
    m = density * library.volume[g]
    xy = reset.rock_xy[e]
    pos = wp.vec3(xy[0], xy[1], surface_z + drop_height - lowest)
    rock.pos[e] = pos
    rock.rot[e] = rot
    rock.vel[e] = wp.vec3(0.0)
    rock.omega[e] = wp.vec3(0.0)
    rock.mass[e] = m
    rock.inv_mass[e] = 1.0 / m
    rock.inertia_body[e] = library.inertia_unit[g] * density
    rock.inv_inertia_body[e] = wp.inverse(library.inertia_unit[g]) / density
    rock.inv_inertia_world[e] = world_inverse_inertia(rot, rock.inv_inertia_body[e])
    rock.bound_radius[e] = library.bound_radius[g]
    rock.geometry[e] = g
    q0 = reset.q0[e]
    machine.q[e] = q0
    machine.q_cur[e] = q0
    machine.q_speed[e] = wp.vec3(0.0)
    load.force[e] = wp.vec3(0.0)
    load.moment[e] = wp.vec3(0.0)
    load.load_rate[e] = wp.spatial_vector()
    if load.cross_sweeps > 0:
        load.cross_spring[e] = wp.mat33(0.0)
        load.cross_damper[e] = wp.mat33(0.0)
    machine.cylinder_speed[e] = wp.vec3(0.0)
    machine.cylinder_force_kN[e] = exc.cylinder_forces_kN(model, q0, wp.vec3(0.0), wp.vec3(0.0))
    rest = exc.support_equilibrium(model, exc.support_loads(model, q0, wp.vec3(0.0), wp.vec3(0.0)))
    machine.base_u[e] = wp.vec3(rest[0], rest[1], rest[2])
    machine.base_u_dot[e] = wp.vec3(0.0)
    pr = wp.vec2(rest[1] - model.tilt_reference[0], rest[2] - model.tilt_reference[1])
    machine.pitch_roll[e] = pr
    machine.base_heave[e] = rest[0] - model.heave_reference
    machine.bucket_centre_base[e] = wp.transform_point(exc.bucket_pose(model, q0), cavity_centre_local)
    machine.rock_pos_base[e] = world_to_base(tilt_rotation(pr), pivot + wp.vec3(0.0, 0.0, machine.base_heave[e]), pos)
    episode_flags[e] = 0


@wp.kernel
def rock_health(
    rock: RockBodies,
    max_speed: float,
    z_floor: float,
    rock_flags: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.int32),
    episode_flags: wp.array(dtype=wp.int32),
):
    """Per-env guard, after the soil's bits: ROCK_FAULT = rock state non-finite or faster than ``max_speed`` (m/s);
    ROCK_BELOW_BED = its CoM below the bed bottom ``z_floor`` now, or a clump sphere's centre in any substep of the
    step (``rock_flags``, from rock_contacts, as ROCK_THROUGH_BUCKET; cleared here for the next step). The step's
    flags are OR-ed into ``episode_flags`` (cleared by a masked reset): every kind seen since the episode began."""
    e = wp.tid()
    x = rock.pos[e]
    v = rock.vel[e]
    f = flags[e] | rock_flags[e]
    bad = not (wp.isfinite(x) and wp.isfinite(v))
    if bad or wp.length(v) > max_speed:
        f = f | ROCK_FAULT
    if x[2] < z_floor:
        f = f | ROCK_BELOW_BED
    flags[e] = f
    rock_flags[e] = 0
    episode_flags[e] = episode_flags[e] | f


# --------------------------------------------------------------------------------------------------
# probes (World.enable_probes: the soak's device-side maxima, rockrl.bench part=soak)
# --------------------------------------------------------------------------------------------------
# columns of World.probe_max (per env, the largest value seen in any substep since World.reset_probes); overlaps as a
# fraction of a radius (soil-soil: the smaller grain's; soil-body and walls: the grain's; rock: the clump sphere's)
PROBE_KEYS = ("overlap_soil_soil", "overlap_soil_wall", "overlap_soil_bucket", "overlap_soil_rock",
              "overlap_rock_bucket", "overlap_rock_ground", "grain_speed", "rock_speed", "rock_point_speed",
              "cylinder_load_ratio")
PROBE_OVERLAP_SOIL_SOIL = wp.constant(0)
PROBE_OVERLAP_SOIL_WALL = wp.constant(1)
PROBE_OVERLAP_SOIL_BUCKET = wp.constant(2)
PROBE_OVERLAP_SOIL_ROCK = wp.constant(3)
PROBE_OVERLAP_ROCK_BUCKET = wp.constant(4)
PROBE_OVERLAP_ROCK_GROUND = wp.constant(5)
PROBE_GRAIN_SPEED = wp.constant(6)
PROBE_ROCK_SPEED = wp.constant(7)
PROBE_ROCK_POINT_SPEED = wp.constant(8)
PROBE_CYLINDER_LOAD = wp.constant(9)


@wp.func
def probe_raise(probe: wp.array2d(dtype=float), e: int, k: int, value: float):
    """probe[e, k] = max(probe[e, k], value); the plain read first spares the atomic where it cannot raise the max
    (most threads: the max only grows), so thousands of grains of one env do not serialise on its cell."""
    if value > probe[e, k]:
        wp.atomic_max(probe, e, k, value)


@wp.kernel
def soil_probe_kernel(
    grains: Grains,
    lists: ContactLists,
    box: BedBox,
    bucket: BucketShape,
    motion: BucketMotion,
    rock: RockBodies,
    spheres: RockSpheres,
    awake_list: int,
    sleep: SleepState,
    probe: wp.array2d(dtype=float),
):
    """Per grain, at the positions this substep's forces saw: its deepest overlap with a list neighbour, a bed
    wall, the bucket plates (the contact query's own) and a rock clump sphere, and its speed, into ``probe``. With
    ``awake_list`` (sim.sleep on) over the awake grains only, as the force kernel: a sleeper is at rest, so its
    overlaps are those it had when it fell asleep (probed then), a pair with a moving grain is that grain's (the lists
    are symmetric), and the wake zones keep every grain within a body's reach awake."""
    i = wp.tid()
    if awake_list != 0:
        if i >= sleep.awake_count[0]:
            return
        i = sleep.awake_ids[i]
    if grains.inv_mass[i] <= 0.0:
        return
    e = i // grains.particles_per_env
    x = grains.pos[i]
    r = grains.radius[i]
    w_soil = float(0.0)
    for slot in range(lists.count[i]):
        j = lists.index[slot, i]
        rj = grains.radius[j]
        w_soil = wp.max(w_soil, (r + rj - wp.length(x - grains.pos[j])) / wp.min(r, rj))
    probe_raise(probe, e, PROBE_OVERLAP_SOIL_SOIL, w_soil)
    w_wall = float(0.0)
    for k in range(NUM_PLANES):
        n, dist = bed_plane(box, x, k)
        w_wall = wp.max(w_wall, (r - dist) / r)
    probe_raise(probe, e, PROBE_OVERLAP_SOIL_WALL, w_wall)
    probe_raise(probe, e, PROBE_GRAIN_SPEED, wp.length(grains.vel[i]))
    hit = sphere_vs_bucket(bucket, motion.xform[e], x, r, bucket.half_thickness)
    if hit.hit == 1:
        probe_raise(probe, e, PROBE_OVERLAP_SOIL_BUCKET, hit.overlap / r)
    if wp.length(x - rock.pos[e]) <= rock.bound_radius[e] + r:
        w_rock = float(0.0)
        for k in range(spheres.per_env):
            si = e * spheres.per_env + k
            rs = spheres.radius[si]
            if rs > 0.0:
                w_rock = wp.max(w_rock, (r + rs - wp.length(x - spheres.pos[si])) / r)
        probe_raise(probe, e, PROBE_OVERLAP_SOIL_ROCK, w_rock)


@wp.kernel
def body_probe_kernel(
    model: exc.ExcavatorModel,
    spheres: RockSpheres,
    bucket: BucketShape,
    rock_bucket_margin: float,
    motion: BucketMotion,
    box: BedBox,
    rock: RockBodies,
    machine: MachineState,
    load: BucketLoad,
    probe: wp.array2d(dtype=float),
):
    """Per rock clump sphere: its deepest overlap with the bucket plates (rock_contacts' query) and the bed box, its
    speed; per env (its first sphere's thread) the rock's CoM speed and the cylinder loads of this substep's bucket
    wrench (the load the next substep's relief check reads, bucket_kinematics) over their relief limits."""
    s = wp.tid()
    e = s // spheres.per_env
    if s == e * spheres.per_env:
        probe_raise(probe, e, PROBE_ROCK_SPEED, wp.length(rock.vel[e]))
        tilt = tilt_rotation(machine.pitch_roll[e])
        cyl = exc.cylinder_forces_kN(model, machine.q_cur[e], wp.quat_rotate_inv(tilt, load.force[e]),
                                     wp.quat_rotate_inv(tilt, load.moment[e]))
        w_load = float(0.0)
        for c in range(3):
            if cyl[c] > 0.0:
                w_load = wp.max(w_load, cyl[c] / model.push_limit_kN[c])
            else:
                w_load = wp.max(w_load, -cyl[c] / model.pull_limit_kN[c])
        probe_raise(probe, e, PROBE_CYLINDER_LOAD, w_load)
    rs = spheres.radius[s]
    if rs <= 0.0:
        return
    x = spheres.pos[s]
    probe_raise(probe, e, PROBE_ROCK_POINT_SPEED, wp.length(spheres.vel[s]))
    hit = sphere_vs_bucket(bucket, motion.xform[e], x, rs, bucket.half_thickness + rock_bucket_margin)
    if hit.hit == 1:
        probe_raise(probe, e, PROBE_OVERLAP_ROCK_BUCKET, hit.overlap / rs)
    w_ground = float(0.0)
    for k in range(NUM_PLANES):
        n, dist = bed_plane(box, x, k)
        w_ground = wp.max(w_ground, (rs - dist) / rs)
    probe_raise(probe, e, PROBE_OVERLAP_ROCK_GROUND, w_ground)


# --------------------------------------------------------------------------------------------------
# host side
# --------------------------------------------------------------------------------------------------


# fault kinds by health bit (World.health, World.episode_flags): the soil's (rockrl.sim.dem HEALTH_*) and the
# rock's. grain_put_back: a grain's centre beyond a wall or the bottom (through it by more than its radius), put back
# in the box; neighbor_overflow: a Verlet list full (contacts dropped); skin_violation: forces at a grain more than
# skin/2 from its list's reference (a contact may be missed). World.FATAL_FLAGS end the episode
FAULT_KINDS = {"soil_nonfinite": int(HEALTH_NONFINITE), "soil_runaway": int(HEALTH_RUNAWAY),
               "grain_put_back": int(HEALTH_OUT_OF_BED), "neighbor_overflow": int(HEALTH_NEIGHBOR_OVERFLOW),
               "skin_violation": int(HEALTH_SKIN_VIOLATION), "rock_fault": int(ROCK_FAULT),
               "rock_below_bed": int(ROCK_BELOW_BED), "rock_through_bucket": int(ROCK_THROUGH_BUCKET)}


def fault_kind_counts(flags) -> dict:
    """{kind: how many of ``flags`` (int bit masks, e.g. per-episode ``fault_flags``) carry its bit} for every kind of
    FAULT_KINDS, and "any": how many carry at least one."""
    f = np.asarray(flags).astype(np.int64).reshape(-1)
    out = {k: int(np.count_nonzero(f & bit)) for k, bit in FAULT_KINDS.items()}
    out["any"] = int(np.count_nonzero(f & sum(FAULT_KINDS.values())))
    return out


@dataclass(frozen=True)
class ContactSettings:
    """Contact parameters of the rigid bodies (``sim.contact``; the values are in conf/sim/default.yaml). The soil's
    friction on them (bucket steel, rock) is the material's: ``material.interface`` (SoilMaterial.steel_friction,
    rock_friction)."""

    rock_steel_friction: float  # rock on a steel bucket (dry, rough rock)
    rock_ground_friction: float
    rock_restitution: float  # rock vs steel / the rigid ground
    rock_rolling_friction: float  # mu_r of the clump spheres on steel / ground (0: the clump shape alone)
    # rock vs soil grains: a rock landing on or pressed into soil deforms it plastically, which the elastic
    # grains alone do not dissipate (the contact dashpot is sized by the light grain's mass, so the heavy rock
    # would ring on its grains); a low restitution stands in for that plastic work
    rock_soil_restitution: float
    # N/m, rock sphere vs steel/ground; 0 = auto: the stiffest spring the soil time step resolves (see
    # World._rock_stiffness; 5e6 at the default fidelity, overlap ~1 mm under a 0.5 t rock)
    rock_stiffness: float
    floor_stiffness: float  # N/m summed over the bucket probes: the ground under the bed
    rock_max_speed: float  # m/s, beyond that the rock state is flagged as runaway
    # extra collision thickness of the bucket plates for rock spheres (m). 0.02-0.04 stops a 4 cm plate pressed
    # onto a rock from cutting into the clump (thrown rocks in ~1/6 scripted scoops at sim=ci), but makes a rock
    # resting in the bucket creep (yaw) at the plate junctions: kept off until the junction contacts are fixed
    rock_bucket_margin: float
    # rigid-rock substeps per soil substep: the rock's own contacts (bucket, ground) and its integration run at
    # dt / rock_substeps, with its auto stiffness for that step, while the soil's push on it is held over the
    # soil substep (multirate). The rock's contact stiffness, and so how still it lies in a tilted bucket,
    # follows the rock's step, not the soil's: a coarse soil step (sim.dt_fraction 0.2) keeps the default's rock
    # with 2. 1 = the rock steps with the soil.
    rock_substeps: int
    # Gauss-Seidel sweeps of the relief valves' solve over the cylinders with each load's response to the other
    # cylinders' speeds (rockrl.sim.excavator, "Relief valves"; add_cylinder_load_response); 0 = each valve solved
    # with its own cylinder's response alone, which meets a load another cylinder's motion presses on it a substep late
    relief_cross_sweeps: int = field(metadata={"least": 0})

    @classmethod
    def from_cfg(cls, cfg) -> "ContactSettings":
        """``sim.contact`` (every field) -> settings; a count is an integer >= 1 (rock_substeps) or >= the field's
        ``least`` metadata (relief_cross_sweeps: 0), a coefficient a number >= 0."""
        kw = {}
        for name, f in cls.__dataclass_fields__.items():
            key = f"sim.contact.{name}"
            require(name in cfg and cfg[name] is not None, key, "missing")
            val = cfg[name]
            if f.type == "int":
                least = f.metadata.get("least", 1)
                require(isinstance(val, int) and not isinstance(val, bool) and val >= least, key,
                        f"must be an integer >= {least}", val)
                kw[name] = int(val)
            else:
                require(isinstance(val, (int, float)) and not isinstance(val, bool), key, "must be a number", val)
                require(val >= 0.0, key, "must be >= 0", val)
                kw[name] = float(val)
        return cls(**kw)


class World:
    """Soil + rock + bucket + machine for ``num_envs`` envs on one Warp device.

    Inputs per control step: ``q_speed_cmd`` (N, vec3, m/s; the env writes it). Outputs (all wp arrays,
    N rows): ``q`` (m), ``q_speed`` (m/s, executed), ``cylinder_force_kN``, ``pitch_roll`` (rad),
    ``bucket_centre_base``, ``rock_pos_base`` (m, base frame), ``rock_pos``/``rock_vel``/``rock_rot`` (world),
    ``health`` (int flags, 0 = fine: FAULT_KINDS), ``episode_flags`` (health OR-ed since the env's last reset).
    ``torch_views()`` gives zero-copy torch tensors of them (and ``grains_put_back``, the soil's per-env count).
    Contact domain randomisation: ``reset_contact_scale`` (N, vec4; soil-soil friction, soil-soil cohesion,
    rock-soil friction, rock-steel friction multipliers) is copied on masked reset into ``soil.friction_scale``,
    ``soil.cohesion_scale``, ``rock_soil_friction_scale``, ``rock_steel_friction_scale`` (1.0 = as configured).
    """

    # health bits that end an episode (the others are diagnostics: counted, logged)
    FATAL_FLAGS = int(HEALTH_NONFINITE | HEALTH_RUNAWAY | ROCK_FAULT | ROCK_BELOW_BED)

    def __init__(self, cfg=None, device: str | None = None, num_envs: int | None = None, bed_bank=None):
        """``cfg``: a composed config (None = the shipped one, rockrl.config.default_config)."""
        from rockrl.config import default_config
        from rockrl.sim.geometry import RockSet, check_rocks_fit, make_bucket_mesh
        from rockrl.sim.bed import BedBank
        from rockrl.sim.dem import SoilDEM
        from rockrl.sim.materials import SoilMaterial

        init_warp()
        cfg = default_config() if cfg is None else cfg
        sim = cfg.sim
        self.device = resolve_device(device if device is not None else sim.device)
        compile_notice(self.device)
        n = num_envs if num_envs is not None else sim.num_envs
        require(n is not None and int(n) >= 1, "sim.num_envs", "must be an integer >= 1", n)
        self.num_envs = int(n)
        bed = sim.bed
        self.x_min, self.x_max = float(bed.x_min), float(bed.x_max)
        self.y_half = float(bed.y_half_width)
        self.surface_z = float(bed.surface_z)
        self.z_floor = self.surface_z - float(bed.depth)
        self.pivot = wp.vec3(0.0, 0.0, self.surface_z)
        # the rock's lowest point starts this far above the soil (paper appendix A: 0.5 m)
        self.drop_height = float(cfg.randomization.drop_height)

        # --- soil
        self.material = SoilMaterial.for_sim(cfg.material, sim)
        control_hz = float(sim.control_hz)
        require(control_hz > 0, "sim.control_hz", "must be > 0", control_hz)
        self.control_dt = 1.0 / control_hz
        substeps = sim.substeps
        if substeps == "auto":
            substeps = self.material.substeps_per(self.control_dt)
        require(int(substeps) >= 1, "sim.substeps", "must be 'auto' or an integer >= 1", substeps)
        self.substeps = int(substeps)
        self.dt = self.control_dt / self.substeps
        self.bed_bank = bed_bank if bed_bank is not None else BedBank.get_or_build(self.material, sim, self.device)
        self.soil = SoilDEM(self.num_envs, self.bed_bank.particles_per_env, self.material, bed, sim, self.device,
                            dt=self.dt)
        self.particles_per_env = self.soil.particles_per_env

        # --- machine, bucket, rocks
        self.machine = exc.ExcavatorParams.from_cfg(cfg.machine)
        self.model = self.machine.to_warp()
        bucket = make_bucket_mesh(**self.machine.bucket_mesh_kwargs())
        self.bucket = bucket
        self.bucket_mesh = wp.Mesh(
            points=wp.array(np.asarray(bucket.vertices, dtype=np.float32), dtype=wp.vec3, device=self.device),
            indices=wp.array(np.asarray(bucket.faces, dtype=np.int32).reshape(-1), dtype=wp.int32, device=self.device),
        )
        self.bucket_shape = make_bucket_shape(self.bucket_mesh, bucket, self.device)
        self.cavity_centre_local = wp.vec3(*np.asarray(bucket.cavity_centre, dtype=float))
        probes = np.asarray(bucket.vertices, dtype=np.float32)
        # the plates' box in the bucket frame, grown by their half thickness (sim.sleep's bucket wake zone)
        lo, hi = probes.min(axis=0), probes.max(axis=0)
        self.bucket_box_centre = wp.vec3(*(0.5 * (lo + hi)).astype(float))
        self.bucket_box_half = wp.vec3(*(0.5 * (hi - lo) + self.bucket_shape.half_thickness).astype(float))
        self.num_probes = len(probes)
        self.bucket_probes = wp.array(probes, dtype=wp.vec3, device=self.device)

        self.rocks = RockSet.from_cfg(cfg.rocks)
        check_rocks_fit(self.rocks.shapes, bucket, 2.0 * self.material.max_radius)
        self.spheres_per_env = int(self.rocks.sphere_local.shape[1])
        self.contact = ContactSettings.from_cfg(sim.contact)
        c = self.contact
        self.rock_dt = self.dt / c.rock_substeps  # s, the rock's own step (ContactSettings.rock_substeps)
        # the soil's friction on the bucket's steel and on the rock: the material's (material.interface)
        self.soil_bucket = self.material.contact_with(self.material.steel_friction)
        self.soil_rock = self.material.contact_with(self.material.rock_friction, restitution=c.rock_soil_restitution)
        kt = self.material.tangential_stiffness_ratio
        self.rock_stiffness = self._rock_stiffness()
        self.rock_bucket = make_contact_material(self.rock_stiffness, c.rock_restitution, kt, c.rock_steel_friction,
                                                 c.rock_rolling_friction)
        self.rock_ground = make_contact_material(self.rock_stiffness, c.rock_restitution, kt, c.rock_ground_friction,
                                                 c.rock_rolling_friction)
        self.probe_stiffness = c.floor_stiffness / self.num_probes
        # the ground the bucket meets lies one largest grain's radius above the bed bottom (the grains' rigid floor):
        # a grain pinched between steel and bottom then overlaps the two by at most its radius in sum, so its centre
        # crosses neither. At the bottom itself the bucket, held only at its relief force (hundreds of kN, against
        # ~1e6 N/m grain springs), crushed a grain pinched under it through the bottom (put back; found by the soak)
        self.bucket_floor_z = self.z_floor + self.material.max_radius
        # critically damped per probe for the bucket-linkage mass scale (~5 t at the tool)
        self.probe_damping = 2.0 * math.sqrt(self.probe_stiffness * 5000.0 / self.num_probes)
        self.probe_rate = wp.vec2(self.probe_stiffness * self.dt, self.probe_damping)  # N s/m, bucket_floor_contacts
        self._allocate()
        self.graph = None
        self.use_graph = wp.get_device(self.device).is_cuda and bool(sim.cuda_graph)
        self.reset_all_default()

    # ------------------------------------------------------------------------------------------
    # A rock may touch steel or the ground at ~8 clump spheres at once, whose springs add up on an effective mass
    # of ~a quarter of the lightest rock's (rotation about the CoM). Symplectic Euler is stable for omega*dt < 2;
    # a rock resting in the bucket only settles (no creep in yaw) for omega*dt <= ~0.5, measured at sim=ci.
    ROCK_CONTACTS = 8.0
    ROCK_OMEGA_DT = 0.5

    def _rock_stiffness(self) -> float:
        m_min = float(np.min(self.rocks.volume)) * 1500.0  # lightest plausible rock
        m_eff = 0.25 * m_min
        k_auto = (self.ROCK_OMEGA_DT / self.rock_dt) ** 2 * m_eff / self.ROCK_CONTACTS
        k = self.contact.rock_stiffness or k_auto
        omega = math.sqrt(self.ROCK_CONTACTS * k / m_eff)
        require(omega * self.rock_dt <= self.ROCK_OMEGA_DT * 1.0001, "sim.contact.rock_stiffness",
                f"too stiff for the rock's dt={self.rock_dt:.2e} s (omega*dt={omega * self.rock_dt:.2f} > "
                f"{self.ROCK_OMEGA_DT}); 0 = auto "
                f"({k_auto:.3g} N/m)", self.contact.rock_stiffness)
        return k

    def _allocate(self):
        N, S, d = self.num_envs, self.spheres_per_env, self.device
        P = self.particles_per_env
        z = lambda n, dt: wp.zeros(n, dtype=dt, device=d)  # noqa: E731
        self.q = z(N, wp.vec3)
        self.q_start = z(N, wp.vec3)
        self.q_cur = z(N, wp.vec3)
        self.bucket_force_sum = z(N, wp.vec3)
        self.bucket_moment_sum = z(N, wp.vec3)
        self.q_speed = z(N, wp.vec3)
        self.q_speed_cmd = z(N, wp.vec3)
        self.cylinder_force_kN = z(N, wp.vec3)
        self.pitch_roll = z(N, wp.vec2)
        self.base_u = z(N, wp.vec3)  # machine body (heave m, pitch rad, roll rad), absolute
        self.base_u_dot = z(N, wp.vec3)
        self.base_heave = z(N, float)  # m, heave relative to the unloaded machine at reference_q
        self.bucket_xform = wp.array([wp.transform_identity()] * N, dtype=wp.transform, device=d)
        self.bucket_lin_vel = z(N, wp.vec3)
        self.bucket_ang_vel = z(N, wp.vec3)
        self.bucket_force = z(N, wp.vec3)
        self.bucket_moment = z(N, wp.vec3)
        # the relief valves' state (exc.actuate): the load's response to each cylinder's speed (N s/m, spring part then
        # dashpot part, summed by the contacts of the last substep), that substep's executed speeds, the bucket's twist
        # per unit cylinder speed
        self.load_rate = z(N, wp.spatial_vector)
        n_cross = N if self.contact.relief_cross_sweeps > 0 else 1  # a placeholder without the sweeps
        self.load_cross_spring = z(n_cross, wp.mat33)  # N s/m, BucketLoad.cross_spring / cross_damper
        self.load_cross_damper = z(n_cross, wp.mat33)
        self.cylinder_speed = z(N, wp.vec3)
        self.cylinder_twist = z(3 * N, wp.spatial_vector)
        self.bucket_wrench_mean = z(N, wp.spatial_vector)
        self.bucket_centre_base = z(N, wp.vec3)
        self.rock_pos = z(N, wp.vec3)
        self.rock_pos_base = z(N, wp.vec3)
        self.rock_rot = wp.array([wp.quat_identity()] * N, dtype=wp.quat, device=d)
        self.rock_vel = z(N, wp.vec3)
        self.rock_omega = z(N, wp.vec3)
        self.rock_mass = z(N, float)
        self.rock_inv_mass = z(N, float)
        self.rock_inertia_body = z(N, wp.mat33)
        self.rock_inv_inertia_body = z(N, wp.mat33)
        self.rock_inv_inertia_world = z(N, wp.mat33)  # refreshed by rock_integrate, read by the contacts
        self.rock_bound_radius = z(N, float)
        self.rock_geometry = z(N, wp.int32)
        self.rock_force = z(N, wp.vec3)
        self.rock_torque = z(N, wp.vec3)
        # the soil's push on the rock over one soil substep, held while the rock substeps (rock_substeps > 1)
        self.rock_soil_force = z(N, wp.vec3)
        self.rock_soil_torque = z(N, wp.vec3)
        self.sphere_local = z(N * S, wp.vec3)
        self.sphere_radius = z(N * S, float)
        self.sphere_pos = z(N * S, wp.vec3)
        self.sphere_vel = z(N * S, wp.vec3)
        self.hist_rock_bucket = z(N * S, wp.vec3)
        self.hist_rock_planes = z(N * S * NUM_PLANES, wp.vec3)
        self.hist_rock_bucket_roll = z(N * S, wp.vec3)
        self.hist_rock_planes_roll = z(N * S * NUM_PLANES, wp.vec3)
        self.hist_soil_bucket_t = z(N * P, wp.vec3)
        self.hist_soil_bucket_r = z(N * P, wp.vec3)
        self.hist_soil_rock_t = z(N * P, wp.vec3)
        self.hist_soil_rock_r = z(N * P, wp.vec3)
        self.hist_soil_active = z(N * P, wp.int32)  # BODY_HIST_BUCKET | BODY_HIST_ROCK bits of each grain's history
        self.body_ids = z(N * P, wp.int32)  # soil_body_broadphase's list: the grains that may touch a body
        self.body_count = z(1, wp.int32)
        if self.soil.sleep_enabled:  # the bucket's and the rock's reach, refreshed every substep (body_wake_zones)
            self.wake_frame = wp.array([wp.transform_identity()] * (2 * N), dtype=wp.transform, device=d)
            self.wake_half = z(N * 2, wp.vec3)
            self.soil.set_wake_zones(self.wake_frame, self.wake_half, 2)
            self.soil.set_body_histories(self.hist_soil_active, self.hist_soil_bucket_t, self.hist_soil_bucket_r,
                                         self.hist_soil_rock_t, self.hist_soil_rock_r)
        self.health = self.soil._health  # per-env flags: soil bits (rockrl.sim.dem HEALTH_*) | ROCK_* bits
        self.rock_flags = z(N, wp.int32)  # ROCK_THROUGH_BUCKET / ROCK_BELOW_BED seen by this step's rock substeps
        self.episode_flags = z(N, wp.int32)  # health bits OR-ed over the episode so far (FAULT_KINDS); reset clears
        self.probe_max = None  # enable_probes: (N, len(PROBE_KEYS)) maxima over the substeps
        # reset inputs (written by the env, then reset() launches)
        self.reset_mask = z(N, wp.int32)
        self.reset_geometry = z(N, wp.int32)
        self.reset_density = z(N, float)
        self.reset_rock_xy = z(N, wp.vec2)
        self.reset_rock_rot = wp.array([wp.quat_identity()] * N, dtype=wp.quat, device=d)
        self.reset_q0 = z(N, wp.vec3)
        self.reset_bed_index = z(N, wp.int32)
        # per-env contact multipliers (domain randomisation, rockrl.task.randomization.CONTACT_SCALE_NAMES order):
        # soil-soil friction, soil-soil cohesion, rock-soil friction, rock-steel friction; 1.0 = as configured
        self.reset_contact_scale = wp.full(N, wp.vec4(1.0), dtype=wp.vec4, device=d)
        self.rock_soil_friction_scale = wp.ones(N, dtype=float, device=d)
        self.rock_steel_friction_scale = wp.ones(N, dtype=float, device=d)
        # rock library
        r = self.rocks
        self.lib_sphere_local = wp.array(np.asarray(r.sphere_local, np.float32).reshape(-1, 3), dtype=wp.vec3, device=d)
        self.lib_sphere_radius = wp.array(np.asarray(r.sphere_radius, np.float32).reshape(-1), dtype=float, device=d)
        self.lib_volume = wp.array(np.asarray(r.volume, np.float32), dtype=float, device=d)
        self.lib_inertia_unit = wp.array(np.asarray(r.inertia_unit, np.float32), dtype=wp.mat33, device=d)
        self.lib_bound_radius = wp.array(np.asarray(r.bounding_radius, np.float32), dtype=float, device=d)
        self._build_kernel_args()

    def _build_kernel_args(self) -> None:
        """The kernels' argument structs, over the arrays of _allocate (which stay in place: the resets, the env and
        the kernels write into them)."""
        self.machine_state = make_struct(
            MachineState, q=self.q, q_start=self.q_start, q_cur=self.q_cur, q_speed=self.q_speed,
            cylinder_speed=self.cylinder_speed, cylinder_force_kN=self.cylinder_force_kN, base_u=self.base_u,
            base_u_dot=self.base_u_dot, pitch_roll=self.pitch_roll, base_heave=self.base_heave,
            bucket_force_sum=self.bucket_force_sum, bucket_moment_sum=self.bucket_moment_sum,
            bucket_wrench_mean=self.bucket_wrench_mean, bucket_centre_base=self.bucket_centre_base,
            rock_pos_base=self.rock_pos_base)
        self.bucket_motion = make_struct(BucketMotion, xform=self.bucket_xform, lin_vel=self.bucket_lin_vel,
                                         ang_vel=self.bucket_ang_vel)
        self.bucket_load = make_struct(BucketLoad, force=self.bucket_force, moment=self.bucket_moment,
                                       cylinder_twist=self.cylinder_twist, load_rate=self.load_rate,
                                       cross_sweeps=self.contact.relief_cross_sweeps,
                                       cross_spring=self.load_cross_spring,
                                       cross_damper=self.load_cross_damper)
        self.rock = make_struct(
            RockBodies, pos=self.rock_pos, rot=self.rock_rot, vel=self.rock_vel, omega=self.rock_omega,
            mass=self.rock_mass, inv_mass=self.rock_inv_mass, inertia_body=self.rock_inertia_body,
            inv_inertia_body=self.rock_inv_inertia_body, inv_inertia_world=self.rock_inv_inertia_world,
            bound_radius=self.rock_bound_radius, geometry=self.rock_geometry, force=self.rock_force,
            torque=self.rock_torque)
        self.rock_spheres = make_struct(RockSpheres, per_env=self.spheres_per_env, local=self.sphere_local,
                                        pos=self.sphere_pos, vel=self.sphere_vel, radius=self.sphere_radius)
        self.rock_hist = make_struct(RockContactHistory, bucket_t=self.hist_rock_bucket,
                                     bucket_r=self.hist_rock_bucket_roll, planes_t=self.hist_rock_planes,
                                     planes_r=self.hist_rock_planes_roll)
        self.soil_body_hist = make_struct(BodyHistories, active=self.hist_soil_active, bucket_t=self.hist_soil_bucket_t,
                                          bucket_r=self.hist_soil_bucket_r, rock_t=self.hist_soil_rock_t,
                                          rock_r=self.hist_soil_rock_r)
        self.reset_inputs = make_struct(ResetInputs, mask=self.reset_mask, geometry=self.reset_geometry,
                                        density=self.reset_density, rock_xy=self.reset_rock_xy,
                                        rock_rot=self.reset_rock_rot, q0=self.reset_q0)
        self.rock_library = make_struct(RockLibrary, sphere_local=self.lib_sphere_local,
                                        sphere_radius=self.lib_sphere_radius, volume=self.lib_volume,
                                        inertia_unit=self.lib_inertia_unit, bound_radius=self.lib_bound_radius)

    # ------------------------------------------------------------------------------------------
    @property
    def num_rock_shapes(self) -> int:
        return int(len(self.rocks.volume))

    def torch_views(self) -> dict:
        """Zero-copy torch views of the per-env state (shared memory with the Warp arrays)."""
        names = ("q", "q_speed", "q_speed_cmd", "cylinder_force_kN", "pitch_roll", "bucket_centre_base",
                 "rock_pos_base", "rock_pos", "rock_vel", "rock_omega", "rock_rot", "rock_mass", "rock_geometry",
                 "bucket_xform", "bucket_lin_vel", "bucket_ang_vel", "bucket_wrench_mean", "health", "episode_flags",
                 "reset_mask", "reset_geometry", "reset_density", "reset_rock_xy", "reset_rock_rot", "reset_q0",
                 "reset_bed_index", "reset_contact_scale")
        views = {k: wp.to_torch(getattr(self, k)) for k in names}
        views["grains_put_back"] = wp.to_torch(self.soil.out_of_bed_count)  # per env, since its last reset
        return views

    # ------------------------------------------------------------------------------------------
    def reset(self):
        """Masked reset from the ``reset_*`` input arrays (written by the caller; mask 1 = reset)."""
        wp.launch(reset_envs, self.num_envs, device=self.device, inputs=[
            self.model, self.reset_inputs, self.rock_library, self.drop_height, self.surface_z, self.pivot,
            self.cavity_centre_local, self.rock, self.rock_spheres, self.rock_hist, self.machine_state,
            self.bucket_load, self.episode_flags])
        wp.launch(clear_masked_particle_history, self.num_envs * self.particles_per_env, device=self.device, inputs=[
            self.reset_mask, self.particles_per_env, self.soil_body_hist])
        self.soil.restore_envs(self.reset_mask, self.bed_bank, self.reset_bed_index)
        wp.launch(set_contact_scales, self.num_envs, device=self.device, inputs=[
            self.reset_mask, self.reset_contact_scale, self.soil.friction_scale, self.soil.cohesion_scale,
            self.rock_soil_friction_scale, self.rock_steel_friction_scale])

    def contact_scales(self) -> np.ndarray:
        """Host copy (N, 4) of the per-env contact multipliers in use (order of ``reset_contact_scale``)."""
        return np.stack([a.numpy() for a in (self.soil.friction_scale, self.soil.cohesion_scale,
                                             self.rock_soil_friction_scale, self.rock_steel_friction_scale)], 1)

    def reset_all_default(self, rock_x: float = -9.5, geometry: int = 0, density: float = 2000.0):
        """Reset every env to one deterministic configuration (used at construction and by tests)."""
        N = self.num_envs
        q0 = self.machine.initial_q_for_rock_x(np.full(N, rock_x))
        self.set_reset_inputs(mask=np.ones(N, np.int32), geometry=np.full(N, geometry, np.int32),
                              density=np.full(N, density, np.float32),
                              rock_xy=np.tile(np.array([rock_x, 0.0], np.float32), (N, 1)),
                              rock_rot=np.tile(np.array([0, 0, 0, 1], np.float32), (N, 1)),
                              q0=q0.astype(np.float32), bed_index=np.arange(N, dtype=np.int32) % self.bed_bank.size)
        self.reset()

    def set_reset_inputs(self, mask, geometry, density, rock_xy, rock_rot, q0, bed_index):
        """Host (numpy) path to fill the reset inputs; the env uses the torch views instead."""
        for arr, val in ((self.reset_mask, mask), (self.reset_geometry, geometry), (self.reset_density, density),
                         (self.reset_rock_xy, rock_xy), (self.reset_rock_rot, rock_rot), (self.reset_q0, q0),
                         (self.reset_bed_index, bed_index)):
            arr.assign(np.ascontiguousarray(val))

    # ------------------------------------------------------------------------------------------
    def step(self):
        """Advance one control step with the speeds in ``q_speed_cmd`` (m/s)."""
        if self.use_graph:
            if self.graph is None:
                self._control_step()  # warm-up: compiles and loads every module before capture
                with wp.ScopedCapture(device=self.device) as capture:
                    self._control_step()
                self.graph = capture.graph
                return  # the captured launch also ran once: two steps would be taken otherwise
            wp.capture_launch(self.graph)
        else:
            self._control_step()

    def _pose_rock_spheres(self):
        """World position and velocity of every clump sphere from the rock's state (the contacts read them)."""
        wp.launch(rock_spheres_to_world, self.num_envs * self.spheres_per_env, device=self.device,
                  inputs=[self.rock, self.rock_spheres])

    def _control_step(self):
        d, N, c = self.device, self.num_envs, self.contact
        soil, machine, motion, load = self.soil, self.machine_state, self.bucket_motion, self.bucket_load
        rock, spheres = self.rock, self.rock_spheres
        wp.launch(excavator_control_begin, N, device=d, inputs=[machine, load])
        for s in range(self.substeps):
            # the rebuild schedule follows the substep index within a control step (capturable)
            soil.rebuild_if_scheduled(s)
            wp.launch(bucket_kinematics, N, device=d, inputs=[
                self.model, machine, self.q_speed_cmd, self.pivot, load, motion, self.dt])
            self._pose_rock_spheres()
            if soil.sleep_enabled:
                wp.launch(body_wake_zones, N, device=d, inputs=[
                    motion, self.bucket_box_centre, self.bucket_box_half, rock, soil.cutoff_extra, soil.wake_zones])
            soil.compute_forces()
            self.body_count.zero_()
            wp.launch(SOIL_BODY_BROADPHASE_KERNELS[soil.awake_list], N * self.particles_per_env, device=d, inputs=[
                soil.grains, soil.sleep, self.bucket_shape, motion, rock, self.soil_body_hist, self.body_ids,
                self.body_count], max_blocks=soil.awake_max_blocks)
            wp.launch(SOIL_BODY_CONTACTS_KERNELS[soil.implicit_damping], N * self.particles_per_env, device=d, inputs=[
                soil.grains, soil.dashpots, self.bucket_shape, motion, load, self.soil_bucket, rock, spheres,
                self.soil_rock, self.rock_soil_friction_scale, self.soil_body_hist, self.body_ids, self.body_count,
                self.dt], max_blocks=soil.awake_max_blocks)
            k = c.rock_substeps
            if k > 1:  # the soil's push (soil_body_contacts), held over the rock substeps
                wp.copy(self.rock_soil_force, self.rock_force)
                wp.copy(self.rock_soil_torque, self.rock_torque)
            for j in range(k):
                if j > 0:
                    self._pose_rock_spheres()  # the rock moved in the previous rock substep
                wp.launch(rock_contacts, N * self.spheres_per_env, device=d, inputs=[
                    spheres, rock, self.bucket_shape, c.rock_bucket_margin, motion, self.rock_bucket,
                    self.rock_steel_friction_scale, soil.box, self.rock_ground, self.rock_hist, load, 1.0 / k,
                    self.rock_flags, self.rock_dt])
                if j == 0:
                    wp.launch(bucket_floor_contacts, N * self.num_probes, device=d, inputs=[
                        self.num_probes, self.bucket_probes, self.probe_stiffness, self.probe_damping,
                        self.bucket_floor_z, motion, load, self.probe_rate])
                wp.launch(rock_integrate, N, device=d, inputs=[
                    rock, int(j < k - 1), self.rock_soil_force, self.rock_soil_torque, self.soil.gravity, self.rock_dt])
            if self.probe_max is not None:
                self._launch_probes()
            soil.integrate()
        wp.launch(excavator_control_end, N, device=d, inputs=[
            self.model, machine, load, rock, self.substeps, self.control_dt, self.pivot, self.cavity_centre_local])
        soil.health()  # writes self.health (the soil's flag array), then the rock's bit is OR-ed in
        wp.launch(rock_health, N, device=d, inputs=[rock, self.contact.rock_max_speed, self.z_floor, self.rock_flags,
                                                    self.health, self.episode_flags])

    # ------------------------------------------------------------------------------------------
    def enable_probes(self) -> None:
        """Track, on the device, per env the largest overlaps, speeds and cylinder load of every substep
        (``probe_max``, columns PROBE_KEYS; rockrl.bench part=soak): two more launches per substep, none in a world
        that does not call this. A CUDA graph captured before is dropped (the next step captures the probes too)."""
        if self.probe_max is None:
            self.probe_max = wp.zeros((self.num_envs, len(PROBE_KEYS)), dtype=float, device=self.device)
            self.graph = None

    def reset_probes(self) -> None:
        self.probe_max.zero_()

    def _launch_probes(self):
        d, N, soil = self.device, self.num_envs, self.soil
        wp.launch(soil_probe_kernel, N * self.particles_per_env, device=d, inputs=[
            soil.grains, soil.lists, soil.box, self.bucket_shape, self.bucket_motion, self.rock, self.rock_spheres,
            soil.awake_list, soil.sleep, self.probe_max], max_blocks=soil.awake_max_blocks)
        wp.launch(body_probe_kernel, N * self.spheres_per_env, device=d, inputs=[
            self.model, self.rock_spheres, self.bucket_shape, self.contact.rock_bucket_margin, self.bucket_motion,
            soil.box, self.rock, self.machine_state, self.bucket_load, self.probe_max])

    # ------------------------------------------------------------------------------------------
    def snapshot(self, env: int = 0) -> dict:
        """Host copy of one env's state for rendering and debugging (slow path, numpy)."""
        P, S = self.particles_per_env, self.spheres_per_env
        sl = slice(env * P, (env + 1) * P)
        ss = slice(env * S, (env + 1) * S)
        radius = self.sphere_radius.numpy()[ss]
        keep = radius > 0
        snap = {
            "soil_pos": self.soil.pos.numpy()[sl],
            "soil_vel": self.soil.vel.numpy()[sl],
            "soil_radius": self.soil.radius.numpy()[sl],
            "rock_pos": self.rock_pos.numpy()[env],
            "rock_rot": self.rock_rot.numpy()[env],
            "rock_sphere_pos": self.sphere_pos.numpy()[ss][keep],
            "rock_sphere_radius": radius[keep],
            "bucket_xform": self.bucket_xform.numpy()[env],
            "q": self.q.numpy()[env],
            "pitch_roll": self.pitch_roll.numpy()[env],
        }
        # on CPU .numpy() aliases the live arrays: copy, so the snapshot does not change as the world steps
        return {k: np.array(v, copy=True) for k, v in snap.items()}


@wp.kernel
def set_contact_scales(
    mask: wp.array(dtype=wp.int32),
    scale: wp.array(dtype=wp.vec4),
    soil_friction: wp.array(dtype=float),
    soil_cohesion: wp.array(dtype=float),
    rock_soil_friction: wp.array(dtype=float),
    rock_steel_friction: wp.array(dtype=float),
):
    """Masked reset of the per-env contact multipliers from ``reset_contact_scale``."""
    e = wp.tid()
    if mask[e] != 0:
        s = scale[e]
        soil_friction[e] = s[0]
        soil_cohesion[e] = s[1]
        rock_soil_friction[e] = s[2]
        rock_steel_friction[e] = s[3]


@wp.kernel
def clear_masked_particle_history(mask: wp.array(dtype=wp.int32), particles_per_env: int, hist: BodyHistories):
    """Masked reset of the grains' soil-body contact springs: zero (a bit of ``hist.active`` left set still holds:
    a set bit allows a zero history)."""
    i = wp.tid()
    if mask[i // particles_per_env] != 0:
        hist.bucket_t[i] = wp.vec3(0.0)
        hist.bucket_r[i] = wp.vec3(0.0)
        hist.rock_t[i] = wp.vec3(0.0)
        hist.rock_r[i] = wp.vec3(0.0)
