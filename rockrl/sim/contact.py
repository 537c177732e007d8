"""The one contact law of the project (Warp ``wp.func``), used by every pair type.

Model (all SI units):

* Normal: linear spring-dashpot, ``F_n = max(k_n * overlap - c_n * v_n, 0) - F_coh`` with
  ``c_n = 2 * zeta * sqrt(k_n * m_eff)``. The repulsive part is clamped at zero, so the dashpot never
  pulls; the only attraction is the cohesion force ``F_coh`` (constant while ``overlap > -cohesion_gap``).
  Because of the clamp the restitution coefficient of this law is *not* ``exp(-zeta*pi/sqrt(1-zeta^2))``;
  :func:`restitution_of_damping_ratio` gives the exact value and :func:`damping_ratio_for_restitution`
  inverts it (materials use it, so the restitution set in a YAML is the one measured).
* Crush limit: beyond ``crush_overlap`` the spring force stops growing (the grain yields). Settled beds overlap
  ~1-2 % of the radius, far below it; it only acts where a kinematic tool squeezes grains against a rock or the
  ground with forces the soft grains cannot carry, and keeps that stored energy (and its release) bounded.
* Tangential (Cundall-Strack): spring ``k_t = k_tangential_ratio * k_n`` on the accumulated tangential
  displacement ``xi`` (per-contact history), plus a dashpot of the same damping ratio; the force is capped
  by Coulomb, ``|F_t| <= mu * F_rep`` with ``F_rep`` the repulsive normal part (which includes the
  cohesion preload), and on sliding the spring is reset to the capped force, so a contact sticks exactly
  (static friction) below the cap.
* Rolling resistance: elastic-plastic spring-dashpot "type C" (Ai, Chen, Rotter & Ooi 2011, Powder
  Technol. 206:269), history ``theta_r`` (rad, vec3) of relative rolling, torque ``-k_r * theta_r`` with
  ``k_r = 2.25 * k_n * mu_r^2 * r_eff^2`` plus a dashpot of the same damping ratio, capped at
  ``mu_r * r_eff * F_rep`` (then the spring holds the capped torque). Unlike a constant-torque
  model it holds a sphere exactly at rest below the threshold (no creep, no chatter); a sphere on a plane
  rests for ``tan(theta) < mu_r``.

Sign conventions: ``normal`` is the unit vector pushing "self" away from "other"; ``overlap > 0`` is
penetration; ``rel_vel``/``rel_omega`` are self minus other (at the contact point for ``rel_vel``); the
returned force/torque act on self.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp


@wp.struct
class ContactMaterial:
    """Parameters of one pair type. Build with :func:`make_contact_material` (validates, derives zeta)."""

    k_normal: float  # N/m, linear normal spring
    damping_ratio: float  # zeta (-), normal and tangential dashpots c = 2 zeta sqrt(k m_eff)
    k_tangential_ratio: float  # k_t / k_n (-)
    friction: float  # Coulomb mu (-)
    rolling_friction: float  # mu_r (-): |rolling torque| <= mu_r * r_eff * F_n
    cohesion_force: float  # N, constant attraction while overlap > -cohesion_gap
    cohesion_gap: float  # m, range of cohesion beyond touching
    crush_overlap: float  # m, overlap beyond which the spring force stops growing (grain yields); 0 = never


@wp.func
def copy_material(mat: ContactMaterial):
    """A fresh copy of ``mat``, field by field: edits to it never write through to the caller's ``mat``."""
    m = ContactMaterial()
    m.k_normal = mat.k_normal
    m.damping_ratio = mat.damping_ratio
    m.k_tangential_ratio = mat.k_tangential_ratio
    m.friction = mat.friction
    m.rolling_friction = mat.rolling_friction
    m.cohesion_force = mat.cohesion_force
    m.cohesion_gap = mat.cohesion_gap
    m.crush_overlap = mat.crush_overlap
    return m


@wp.func
def scaled_material(mat: ContactMaterial, friction_scale: float, cohesion_scale: float):
    """``mat`` with its Coulomb friction and cohesion force multiplied by per-env factors (domain
    randomisation, rockrl.task.randomization; 1.0 = unchanged, exactly: x * 1.0 is x in IEEE arithmetic)."""
    m = copy_material(mat)
    m.friction = mat.friction * friction_scale
    m.cohesion_force = mat.cohesion_force * cohesion_scale
    return m


@wp.func
def normal_dashpot(mat: ContactMaterial, m_eff: float):
    """c_n = 2 zeta sqrt(k_n m_eff) (N s/m), the normal dashpot of a contact of pair mass ``m_eff``."""
    return 2.0 * mat.damping_ratio * wp.sqrt(mat.k_normal * m_eff)


@wp.func
def tangential_dashpot(mat: ContactMaterial, k_t: float, m_eff: float):
    """c_t = 2 zeta sqrt(k_t m_eff) (N s/m), the tangential dashpot (same damping ratio as the normal one)."""
    return 2.0 * mat.damping_ratio * wp.sqrt(k_t * m_eff)


@wp.func
def rolling_stiffness(mat: ContactMaterial, r_eff: float):
    """k_r = 2.25 k_n mu_r^2 r_eff^2 (N m/rad), the type-C rolling spring (Ai et al. 2011)."""
    return 2.25 * mat.k_normal * mat.rolling_friction * mat.rolling_friction * r_eff * r_eff


@wp.func
def rolling_dashpot(mat: ContactMaterial, k_r: float, m_eff: float, r_eff: float):
    """C_r = 2 zeta sqrt(k_r I_r) (N m s/rad) with the rolling inertia I_r = 1.4 m_eff r_eff^2 (kg m^2)."""
    return 2.0 * mat.damping_ratio * wp.sqrt(k_r * 1.4 * m_eff * r_eff * r_eff)


@wp.func
def normal_load_rate(mat: ContactMaterial, overlap: float, m_eff: float, dt: float):
    """(k_n dt, c_n) (N s/m): the normal force's response over one step of ``dt`` to the normal speed of the law of
    :func:`contact_force` with the other side held still, its spring (none beyond the crush limit) and its dashpot
    part; 0 out of contact. After one more step at speed v from v_prev: dF_n = k_n dt v + c_n (v - v_prev). What a
    kinematic body pressing on the contact meets (the relief valves of rockrl.sim.excavator solve with it)."""
    if overlap <= 0.0:
        return wp.vec2(0.0, 0.0)
    k = mat.k_normal
    if mat.crush_overlap > 0.0 and overlap >= mat.crush_overlap:
        k = 0.0
    return wp.vec2(k * dt, normal_dashpot(mat, m_eff))


@wp.struct
class ContactResult:
    force: wp.vec3  # N, on self
    tangential_spring: wp.vec3  # m, updated history xi
    normal_force: float  # N, repulsive normal part F_rep >= 0 (used for friction/rolling caps)


@wp.struct
class RollingResult:
    torque: wp.vec3  # N m, on self
    rolling_spring: wp.vec3  # rad, updated history theta_r


@wp.func
def contact_force(
    mat: ContactMaterial,
    normal: wp.vec3,
    overlap: float,
    rel_vel: wp.vec3,
    m_eff: float,
    tangential_spring: wp.vec3,
    dt: float,
):
    """Force on self (N) and updated tangential history for one contact; zero outside range."""
    res = ContactResult()
    res.force = wp.vec3(0.0)
    res.tangential_spring = wp.vec3(0.0)
    res.normal_force = 0.0
    if overlap <= -mat.cohesion_gap or (overlap <= 0.0 and mat.cohesion_force <= 0.0):
        return res
    fn_rep = float(0.0)
    ft = wp.vec3(0.0)
    xi = wp.vec3(0.0)
    if overlap > 0.0:
        vn = wp.dot(rel_vel, normal)
        c_n = normal_dashpot(mat, m_eff)
        spring_overlap = overlap
        if mat.crush_overlap > 0.0:
            spring_overlap = wp.min(overlap, mat.crush_overlap)
        fn_rep = wp.max(mat.k_normal * spring_overlap - c_n * vn, 0.0)
        vt = rel_vel - vn * normal
        k_t = mat.k_tangential_ratio * mat.k_normal
        if k_t > 0.0 and mat.friction > 0.0:
            # keep the history in the current tangent plane (contact frame rotates with the pair)
            xi = tangential_spring - wp.dot(tangential_spring, normal) * normal
            xi = xi + vt * dt
            c_t = tangential_dashpot(mat, k_t, m_eff)
            ft = -k_t * xi - c_t * vt
            ft_max = mat.friction * fn_rep
            ft_mag = wp.length(ft)
            if ft_mag > ft_max:
                # sliding: force on the Coulomb cone, spring holds exactly that force
                if ft_mag > 0.0:
                    ft = ft * (ft_max / ft_mag)
                xi = -ft / k_t
    res.force = (fn_rep - mat.cohesion_force) * normal + ft
    res.tangential_spring = xi
    res.normal_force = fn_rep
    return res


@wp.func
def rolling_resistance_torque(
    mat: ContactMaterial,
    rel_omega: wp.vec3,
    normal: wp.vec3,
    normal_force_mag: float,
    r_eff: float,
    m_eff: float,
    rolling_spring: wp.vec3,
    dt: float,
):
    """Type-C rolling torque on self (N m) and updated rolling history (rad).

    ``rel_omega`` = omega_self - omega_other (rad/s); only its tangential (rolling) part is resisted,
    twisting about the normal is free. ``r_eff`` = r_i r_j / (r_i + r_j) for a pair, the radius for a wall.
    A viscous part C_r = 2 zeta sqrt(k_r I_r) makes the rolling spring settle instead of ringing, with
    the rolling inertia I_r = 1.4 m_eff r_eff^2 (kg m^2): exactly Ai et al.'s I + m r^2 for a sphere on a
    fixed surface; for two equal spheres it is 1/4 of theirs (rolling dashpot at zeta/2, within the range
    of their free damping parameter) -- chosen so the function needs only the pair's m_eff and r_eff.
    """
    res = RollingResult()
    res.torque = wp.vec3(0.0)
    res.rolling_spring = wp.vec3(0.0)
    if mat.rolling_friction <= 0.0 or normal_force_mag <= 0.0:
        return res
    w_roll = rel_omega - wp.dot(rel_omega, normal) * normal
    theta = rolling_spring - wp.dot(rolling_spring, normal) * normal
    theta = theta + w_roll * dt
    k_r = rolling_stiffness(mat, r_eff)
    c_r = rolling_dashpot(mat, k_r, m_eff, r_eff)
    m = -k_r * theta - c_r * w_roll
    m_max = mat.rolling_friction * r_eff * normal_force_mag
    m_mag = wp.length(m)
    if m_mag > m_max:
        m = m * (m_max / m_mag)
        theta = -m / k_r
    res.torque = m
    res.rolling_spring = theta
    return res


# --------------------------------------------------------------------------------------------------
# opt-in linearly implicit dashpots (sim.contact_damping: implicit; sim=fast)
# --------------------------------------------------------------------------------------------------
# The explicit step limits a strongly damped packing: a grain with Z contacts sees a damping rate ~Z c / m, and
# symplectic Euler needs h * (that rate) below ~2. The implicit option treats the dashpots of a grain with
# v_{n+1} (backward Euler on the damping, its Jacobian approximated by its diagonal D_i = sum of the dashpot
# coefficients of the grain's contacts):  v_{n+1} = v_n + h F_n / (m_i + h D_i)  (same for omega with the
# rotational D). At rest (F = 0) nothing changes; in a collision the grain responds as if its mass were
# m_i + h D_i. A binary collision is then a spring-dashpot of pair mass m_eff' = m_eff (1 + beta zeta' omega0 h)
# (beta = 2 m_eff^2 (1/m_i^2 + 1/m_j^2): 1 for equal spheres, 2 for a fixed wall), so the damping ratio it acts
# with is zeta' / sqrt(1 + beta zeta' omega0 h). The contact is therefore run with zeta' solving
# zeta' / sqrt(1 + beta zeta' omega0 h) = zeta (the material's zeta from its restitution), which keeps the
# binary restitution (measured: dev/dt_check.py --contact-damping implicit).


@wp.func
def implicit_damping_ratio(zeta: float, omega_h: float, beta: float):
    """zeta' with zeta' / sqrt(1 + beta zeta' omega_h) = zeta (positive root); omega_h = sqrt(k/m_eff) dt."""
    b = beta * omega_h * zeta * zeta
    return 0.5 * (b + wp.sqrt(b * b + 4.0 * zeta * zeta))


def implicit_damping_ratio_host(zeta: float, omega_h: float, beta: float) -> float:
    """Host version of :func:`implicit_damping_ratio`."""
    b = beta * omega_h * zeta * zeta
    return 0.5 * (b + math.sqrt(b * b + 4.0 * zeta * zeta))


@wp.func
def implicit_beta(inv_m_self: float, inv_m_other: float):
    """beta = 2 m_eff^2 (1/m_i^2 + 1/m_j^2) of a pair (inv_m_other = 0: a fixed wall, beta = 2)."""
    m_eff = 1.0 / (inv_m_self + inv_m_other)
    return 2.0 * m_eff * m_eff * (inv_m_self * inv_m_self + inv_m_other * inv_m_other)


@wp.func
def implicit_contact_material(mat: ContactMaterial, m_eff: float, beta: float, dt: float):
    """``mat`` with the damping ratio zeta' that the implicit dashpot needs to deliver mat's restitution."""
    m = copy_material(mat)
    m.damping_ratio = implicit_damping_ratio(mat.damping_ratio, wp.sqrt(mat.k_normal / m_eff) * dt, beta)
    return m


@wp.func
def dashpot_rates(mat: ContactMaterial, overlap: float, arm: float, r_eff: float, m_eff: float):
    """Diagonal of the damping Jacobian of one contact on self: (linear N s/m, rotational N m s).

    Linear: c_n (the largest eigenvalue of c_n nn^T + c_t (1 - nn^T), c_t < c_n); rotational: the tangential
    dashpot's c_t arm^2 plus the rolling dashpot's c_r (the coefficients :func:`contact_force` and
    :func:`rolling_resistance_torque` use). Zero where the dashpots do not act (no overlap).
    """
    r = wp.vec2(0.0, 0.0)
    if overlap > 0.0:
        ang = float(0.0)
        k_t = mat.k_tangential_ratio * mat.k_normal
        if k_t > 0.0 and mat.friction > 0.0:
            ang += tangential_dashpot(mat, k_t, m_eff) * arm * arm
        if mat.rolling_friction > 0.0:
            ang += rolling_dashpot(mat, rolling_stiffness(mat, r_eff), m_eff, r_eff)
        r = wp.vec2(normal_dashpot(mat, m_eff), ang)
    return r


@wp.func
def implicit_contact(mat: ContactMaterial, m_eff: float, beta: float, dt: float, overlap: float, arm: float,
                     r_eff: float):
    """One contact under the implicit option: (``mat`` with zeta', :func:`implicit_contact_material`) and that
    contact's diagonal dashpot rates on self (:func:`dashpot_rates`), to be added to the grain's D."""
    m = implicit_contact_material(mat, m_eff, beta, dt)
    return m, dashpot_rates(m, overlap, arm, r_eff, m_eff)


CONTACT_DAMPING_MODES = ("explicit", "implicit")


@wp.func
def contact_duration(k: float, m_eff: float, zeta: float):
    """Binary contact time t_c = pi / omega_d (s) of the *unclamped* linear dashpot, zeta < 1."""
    omega0 = wp.sqrt(k / m_eff)
    return wp.pi / (omega0 * wp.sqrt(1.0 - zeta * zeta))


def contact_duration_host(k: float, m_eff: float, zeta: float = 0.0) -> float:
    """Host version of :func:`contact_duration` (s)."""
    return math.pi / (math.sqrt(k / m_eff) * math.sqrt(1.0 - zeta * zeta))


def restitution_of_damping_ratio(zeta: float) -> float:
    """Exact restitution of the clamped linear spring-dashpot (normal force never negative).

    The overlap is x(t) = v0/w_d e^{-z w t} sin(w_d t); the contact ends when k x + c x' = 0, i.e. at
    w_d t_e = pi - atan2(2 z sqrt(1-z^2), 1 - 2 z^2) (Schwager & Poeschel 2007), and e = |x'(t_e)| / v0.
    Valid for 0 <= zeta < 1.
    """
    if zeta <= 0.0:
        return 1.0
    s = math.sqrt(1.0 - zeta * zeta)
    phase = math.pi - math.atan2(2.0 * zeta * s, 1.0 - 2.0 * zeta * zeta)
    t = phase / s  # in units of 1/omega0
    # x'(t) / v0 = e^{-z t}(cos(s t) - z/s sin(s t))
    return abs(math.exp(-zeta * t) * (math.cos(phase) - zeta / s * math.sin(phase)))


MIN_RESTITUTION = 0.1354  # restitution_of_damping_ratio(0.999), ~e^-2


def damping_ratio_for_restitution(e: float) -> float:
    """Damping ratio zeta giving restitution ``e`` for the clamped law (bisection).

    The clamped underdamped dashpot cannot dissipate more than e -> e^-2 ~ 0.135 (zeta -> 1), so
    ``MIN_RESTITUTION <= e <= 1`` is required.
    """
    if e >= 1.0:
        return 0.0
    if not e >= MIN_RESTITUTION:
        raise ValueError(f"restitution {e} below {MIN_RESTITUTION:.3f}, the minimum of the clamped dashpot")
    lo, hi = 0.0, 0.999
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if restitution_of_damping_ratio(mid) > e:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def damping_ratio_unclamped(e: float) -> float:
    """zeta = -ln e / sqrt(pi^2 + ln^2 e): the textbook relation for the unclamped dashpot (reference)."""
    le = math.log(e)
    return -le / math.sqrt(math.pi**2 + le * le)


def make_contact_material(
    k_normal: float,
    restitution: float,
    k_tangential_ratio: float,
    friction: float,
    rolling_friction: float = 0.0,
    cohesion_force: float = 0.0,
    cohesion_gap: float = 0.0,
    crush_overlap: float = 0.0,
) -> ContactMaterial:
    """Build a :class:`ContactMaterial`; zeta from ``restitution`` (1.0 = undamped)."""
    mat = ContactMaterial()
    mat.k_normal = float(k_normal)
    mat.damping_ratio = float(damping_ratio_for_restitution(float(restitution)))
    mat.k_tangential_ratio = float(k_tangential_ratio)
    mat.friction = float(friction)
    mat.rolling_friction = float(rolling_friction)
    mat.cohesion_force = float(cohesion_force)
    mat.cohesion_gap = float(cohesion_gap)
    mat.crush_overlap = float(crush_overlap)
    return mat


def contact_material_dict(mat: ContactMaterial) -> dict:
    """Plain-Python view of a ContactMaterial (for hashing, logging)."""
    keys = ("k_normal", "damping_ratio", "k_tangential_ratio", "friction", "rolling_friction",
            "cohesion_force", "cohesion_gap", "crush_overlap")
    return {k: float(np.float32(getattr(mat, k))) for k in keys}


@wp.struct
class ContactWrench:
    force: wp.vec3  # N, on self, at its centre of mass
    torque: wp.vec3  # N m, on self, about its centre of mass
    tangential_spring: wp.vec3  # m, updated history
    rolling_spring: wp.vec3  # rad, updated history
    normal_force: float  # N, repulsive normal part


@wp.func
def sphere_contact_wrench(
    mat: ContactMaterial,
    normal: wp.vec3,
    overlap: float,
    arm: float,
    rel_vel_contact: wp.vec3,
    rel_omega: wp.vec3,
    r_eff: float,
    m_eff: float,
    tangential_spring: wp.vec3,
    rolling_spring: wp.vec3,
    dt: float,
):
    """Full wrench on a sphere ("self") from one contact: contact_force + its moment + rolling torque.

    ``arm`` (m) is the distance from self's centre to the contact point, which lies at
    ``centre - arm * normal``; ``rel_vel_contact`` is the relative velocity of the contact points.
    """
    c = contact_force(mat, normal, overlap, rel_vel_contact, m_eff, tangential_spring, dt)
    roll = rolling_resistance_torque(mat, rel_omega, normal, c.normal_force, r_eff, m_eff, rolling_spring, dt)
    w = ContactWrench()
    w.force = c.force
    # moment of the force about the centre; the normal part has no moment (lever parallel to normal)
    w.torque = wp.cross(-arm * normal, c.force) + roll.torque
    w.tangential_spring = c.tangential_spring
    w.rolling_spring = roll.rolling_spring
    w.normal_force = c.normal_force
    return w
