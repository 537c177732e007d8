"""CAT 365-class excavator: closed-chain linkage kinematics, cylinder forces, actuation, base tilt.

Frames (see conf/machine/cat365.yaml): base frame at the swing pin, x to the rear (work area at -x), z up; the
manipulator is planar in x-z. Planar points are ``(x, z)`` pairs (``wp.vec2`` / numpy (2,)). A planar angle
``beta`` is a rotation about +y: a link at angle beta points along ``(cos beta, -sin beta)``, so beta = pi
points at the work area and increasing beta raises a forward-pointing link. Link-local points (x_l, z_l)
map to ``pivot + R_y(beta) (x_l, z_l)``; the YAML writes them as [along, height] = (x_l, -z_l).

Mechanism (all pins revolute, all links rigid):
    boom   about the boom foot F, driven by the boom cylinder(s) upper-frame pin -> boom pin (triangle);
    arm    about the arm pin A on the boom, driven by the arm cylinder boom pin -> arm lever (triangle);
    bucket about the bucket pin P on the arm, driven by the bucket cylinder (arm pin -> rocker joint K)
           through a four-bar: rocker R-K on the arm, link K-J, bucket crank P-J.
    q_i = cylinder length - reference length (m, + = extension). Boom extension raises the boom, arm and
    bucket extension curl in (toward the machine).

Each closure is one circle intersection (``triangle_apex``), with an analytic derivative of the apex angle
w.r.t. the cylinder length; the four-bar ratio comes from the rigid-link velocity constraint
(v_J - v_K).(J - K) = 0. So the Jacobian d(pin_x, pin_z, alpha)/dq is exact, no finite differences.

Statics (quasi-static): cylinder force F_i = -tau_i * dtheta_i/dq_i by virtual work, with tau_i the
y-moment about joint i of every load distal to it (link weights incl. lumped cylinders, bucket contact
wrench). Inertia is left out on purpose: at the cylinder speed limits the link rates are < 0.3 rad/s, so
centripetal terms are < 1 % of the link weights, and the only large accelerations are the instantaneous
speed steps the paper's actuator model itself idealises (a 0.3 m/s step in one 1/60 s step would put a
~1000 kN inertial spike on the boom cylinder, an artefact of the idealisation, not a load).

Relief valves (``actuate``): below its relief valve's cracking pressure a cylinder is a flow source, at the
commanded speed clamped to its speed limit (rigid oil: the paper's actuator idealisation). Each cylinder function has
its own relief valve on each chamber (cap end: push loads, annulus: pull loads), a direct-acting valve with a linear
pressure-flow characteristic over its pressure override o = ``relief_override`` (Esposito, *Fluid Power with
Applications*, ch. 8: a relief valve's pressure setting is the pressure at which it passes the full pump flow; it
cracks below it, the difference being the override):

    Q_r = 0  (p <= p_c),   Q_r = Q_max (p - p_c) / (p_set - p_c)  (p > p_c),   p_c = p_set / (1 + o)

with p_set = ``relief_pressure`` and Q_max = A v_max, the cylinder's flow at its speed limit. The flow balance at the
piston (A v = A v_cmd - Q_r) written for the load F = p A (kN; F_set = p_set A is the capacity force_limits_kN, or
pull_force_limits_kN with the annulus area):

    v = v_cmd - G (F - F_c),   G = v_max / (F_set - F_c)  (m/s per kN; push side, pull mirrored)

so a cylinder stalled (v = 0) at full command holds F_set, at a smaller command a little less (down to F_c), and a
load beyond that drives it back (the valve passes more than the pump's flow), at its speed limit at most.

The load is the bucket's contact wrench (+ link gravity), whose penalty springs and dashpots respond to the bucket's
motion within one substep dt. Per cylinder i, over the bucket's contacts (normal n, spring k_n, dashpot c_n; u_i the
contact point's velocity per unit speed of cylinder i; d the contact's force per unit repulsive normal force, n plus
the friction that follows the normal force, mu t on a sliding contact), K_i = sum k_n dt (n . u_i) (d . u_i) and
C_i = sum c_n (n . u_i) (d . u_i) (N s/m, summed by the world's contact kernels with the wrench, rockrl.sim.world): one
more substep at speed v after v_prev changes the load by K_i v + C_i (v - v_prev). Against soil and the bed bottom
S_i v_max = (K_i + C_i) v_max is 3-30 x F_set, so the characteristic cannot be applied explicitly (the last substep's
load setting this one's speed): any characteristic steeper than F_set / (S_i v_max) limit-cycles, as a stall switch
did (0.4 <-> 3-12 x relief on alternate substeps). It is solved implicitly with that linearised load, per cylinder (its
own load, K_i, C_i and last speed: the valves do not couple the cylinders):

    F_p = F_prev + K_i v_prev + S_i (v_cmd - v_prev)     (the load after this substep at the commanded speed)
    v = v_cmd                      if -F_c,pull <= F_p <= F_c,push   (valve closed: the flow source, bitwise)
    v = v_cmd - G (F_p - F_c) / (1 + G S_i)         otherwise (push; pull mirrored), clamped to +-v_max

so that the load after the substep lies on the valve's line. S_i -> 0 is the explicit characteristic, S_i -> infinity
force control at F = F_c + (v_cmd - v) / G. A true response S_true other than S_i leaves a residual that shrinks by
~(1 - S_true / S_i) per substep (stable for S_true < 2 S_i): the sums hold the grains still for the substep (they
recede: an over-estimate) and leave out the tangential springs of sticking contacts. Without the friction term (d = n)
a bucket pressed into the ground at relief met ~2 x S_i and its boom cycled between 0.4 and 1.4 x relief on
alternate substeps. Left out on purpose: the oil's compressibility (beta A^2 / V ~ 7.5e7 N/m for the boom pair with
a mineral oil's beta ~ 1.4 GPa and V ~ 0.03 m^3 per cap chamber at mid stroke: 2.6 cm of rod under its relief load),
which would lag every loaded motion behind its command, so below cracking the cylinders stay rigid. Not caught: a
contact that appears within a substep (the sums come from the last one) loads the cylinder once at the speed it had,
and, by default, the other cylinders' motion loads this one through the contacts a substep before its valve sees it
(a bucket curled into the ground at full speed while the arm holds it there at relief: single substeps at 12 x relief
on the arm, tests/test_world.py). ``sim.contact.relief_cross_sweeps`` = n > 0 adds each load's response to the other
cylinders' speeds, S_ij = sum (k_n dt + c_n) (d . u_i) (n . u_j), and solves the valves by n Gauss-Seidel sweeps
over the cylinders, each reading the others' speeds as the sweep has them (the valves still act on their own
cylinder's load; the coupling is the contacts'): with 3 sweeps that substep reads 3 x. Off by default: it moves
every trajectory that presses the ground, so the presets' figures were measured without it.

Base tilt: the manipulator's link weights and the bucket contact wrench act on the upper structure; with
the rest of the machine they stand on one-sided vertical springs over both track footprints (2 rows per
shoe x ``springs_along``). The machine body moves in heave, pitch and roll on these springs (damped, never
pulling) with its mass and pitch/roll inertia, integrated every DEM substep from the contact wrench of the
last substep (``base_state_step``): so a bucket pressed into the ground lifts the front only as far as the
reaction it meets, as on a real machine, instead of a quasi-static jump to the tipped state. The
quasi-static equilibrium (Newton's method on the convex spring potential, an active set handling lift-off)
is kept as the reference the dynamics settle to (tests) and sets the state at reset. Pitch theta > 0 = front
(-x side) up; roll phi > 0 = +y side up (rotation about +x). The reported tilt is relative to the unloaded
machine with the manipulator at ``base.reference_q``; beyond ``base.tilt_limit`` (tipping) it is held there.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import warp as wp

from rockrl.util.errors import ConfigError, require

# no kernel here is differentiated: built without adjoints (a third of the CPU build time)
wp.set_module_options({"enable_backward": False})

CYLINDERS = ("boom", "arm", "bucket")


# ------------------------------------------------------------------------------------------------------
# parameters (host)
# ------------------------------------------------------------------------------------------------------


def _local(p) -> np.ndarray:
    """YAML [along, height] -> link-local (x_l, z_l)."""
    return np.array([float(p[0]), -float(p[1])])


def _get(d: Mapping, key: str):
    cur: Any = d
    for part in key.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            raise ConfigError(f"machine.{key}: missing")
        cur = cur[part]
    return cur


def _vec(d: Mapping, key: str, n: int) -> np.ndarray:
    v = _get(d, key)
    try:
        a = np.asarray(list(v), dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"machine.{key}: must be a list of {n} numbers, got {v!r}") from None
    require(a.shape == (n,) and np.all(np.isfinite(a)), f"machine.{key}", f"must be {n} finite numbers", v)
    return a


def _num(d: Mapping, key: str, positive: bool = True) -> float:
    v = _get(d, key)
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"machine.{key}: must be a number, got {v!r}") from None
    require(np.isfinite(x) and (x > 0 or not positive), f"machine.{key}", "must be a positive number" if positive
            else "must be finite", v)
    return x


@dataclass(frozen=True, eq=False)
class ExcavatorParams:
    """Every number of the machine (SI units; forces in kN where the name says so). Planar points are (x, z)
    in the base frame or link-local (x_l, z_l), see the module docstring. Build with ``from_cfg``."""

    gravity: float
    speed_limits: np.ndarray          # (3,) m/s
    reference_length: np.ndarray      # (3,) m, cylinder length at q = 0
    stroke_min: np.ndarray            # (3,) m, q at full retraction
    stroke_max: np.ndarray            # (3,) m, q at full extension
    force_limits_kN: np.ndarray       # (3,) kN, push (extension) capacity: relief pressure x bore area x count
    pull_force_limits_kN: np.ndarray  # (3,) kN, pull capacity: relief pressure x annulus area x count
    relief_override: float            # -, (full-flow - cracking) / cracking pressure of the relief valves (actuate)
    boom_foot: np.ndarray             # (2,) base
    boom_cylinder_base: np.ndarray    # (2,) base
    boom_cylinder_rod: np.ndarray     # (2,) boom-local
    boom_arm_pin: np.ndarray          # (2,) boom-local
    boom_arm_cylinder_base: np.ndarray  # (2,) boom-local
    arm_cylinder_rod: np.ndarray      # (2,) arm-local
    arm_bucket_pin: np.ndarray        # (2,) arm-local
    arm_bucket_cylinder_base: np.ndarray  # (2,) arm-local
    arm_rocker_pivot: np.ndarray      # (2,) arm-local
    rocker_length: float
    link_length: float
    bucket_link_pin: np.ndarray       # (2,) frame B (x_B, z_B)
    tip_radius: float
    bucket_width: float
    branches: np.ndarray              # (4,) +-1: boom, arm, rocker, link closures
    link_mass: np.ndarray             # (3,) kg: boom, arm, bucket (lumped)
    link_cog: np.ndarray              # (3, 2) link-local CoGs
    operating_weight: float           # kg
    rest_cog_x: float                 # m, base x of the CoG of the machine without boom/arm/bucket
    ground_z: float
    track_length: float
    track_gauge: float
    shoe_width: float
    subgrade_modulus: float           # N/m^3
    springs_along: int
    tilt_limit: float                 # rad
    reference_q: np.ndarray           # (3,)
    tilt_reference: np.ndarray        # (2,) rad, raw (pitch, roll) of the unloaded machine at reference_q
    heave_reference: float            # m, raw heave (+ up) of the unloaded machine at reference_q
    base_inertia: np.ndarray          # (2,) kg m^2, pitch and roll inertia of the whole machine about the pivot
    base_damping_ratio: float         # of the heave mode on the track springs (pitch/roll follow, see docstring)
    table_lower_edges: np.ndarray     # (K-1,) descending
    table_q: np.ndarray               # (K, 3)

    def __post_init__(self):
        for f in dataclasses.fields(self):  # shared by env, world and renderer: no silent in-place edits
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v.flags.writeable = False

    @property
    def rest_mass(self) -> float:
        return self.operating_weight - float(self.link_mass.sum())

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_cfg(cls, cfg) -> "ExcavatorParams":
        """From the ``machine`` config group (DictConfig or mapping); ConfigError names the bad key."""
        try:
            from omegaconf import DictConfig, OmegaConf

            if isinstance(cfg, DictConfig):
                cfg = OmegaConf.to_container(cfg, resolve=True)
        except ImportError:  # pragma: no cover - omegaconf is a dependency
            pass
        require(isinstance(cfg, Mapping), "machine", "must be a mapping (conf/machine/*.yaml)", type(cfg).__name__)
        d = cfg
        speed = _vec(d, "speed_limits", 3)
        require(np.all(speed > 0), "machine.speed_limits", "must be > 0 m/s", speed.tolist())
        p_relief = _num(d, "relief_pressure")
        override = _num(d, "relief_override")
        require(override <= 1.0, "machine.relief_override", "must be in (0, 1] (a fraction of the cracking pressure)",
                override)
        ref, smin, smax, push, pull = (np.zeros(3) for _ in range(5))
        for i, name in enumerate(CYLINDERS):
            k = f"cylinders.{name}"
            lr, le, l0 = (_num(d, f"{k}.{f}") for f in ("retracted_length", "extended_length", "reference_length"))
            require(lr < le <= 2.0 * lr, f"machine.{k}", "needs retracted < extended <= 2 x retracted (the stroke "
                    "must fit inside the cylinder)", (lr, le))
            bore, rod, count = _num(d, f"{k}.bore"), _num(d, f"{k}.rod"), _num(d, f"{k}.count")
            require(rod < bore, f"machine.{k}.rod", "must be smaller than the bore", rod)
            require(float(count).is_integer(), f"machine.{k}.count", "must be a whole number", count)
            ref[i], smin[i], smax[i] = l0, lr - l0, le - l0
            push[i] = p_relief * np.pi / 4 * bore**2 * count / 1e3
            pull[i] = p_relief * np.pi / 4 * (bore**2 - rod**2) * count / 1e3
        g = "geometry"
        lb, la = _num(d, f"{g}.boom.length"), _num(d, f"{g}.arm.length")
        branches = np.array([_num(d, f"{g}.branches.{b}", positive=False) for b in ("boom", "arm", "rocker", "link")])
        require(np.all(np.abs(branches) == 1), f"machine.{g}.branches", "must each be +1 or -1", branches.tolist())
        masses = np.array([_num(d, f"masses.{n}") for n in CYLINDERS])
        w = _num(d, "masses.operating_weight")
        require(masses.sum() < w, "machine.masses", "boom + arm + bucket must be lighter than operating_weight",
                masses.sum())
        raw_edges = _get(d, "initial_configuration.lower_edges")
        require(isinstance(raw_edges, (list, tuple)) and len(raw_edges) >= 1, "machine.initial_configuration.lower_edges",
                "must be a list of band edges", raw_edges)
        edges = _vec(d, "initial_configuration.lower_edges", len(raw_edges))
        rows = np.asarray(_get(d, "initial_configuration.q"), dtype=np.float64)
        require(rows.ndim == 2 and rows.shape == (len(edges) + 1, 3), "machine.initial_configuration.q",
                f"must be {len(edges) + 1} rows of 3 (one more than lower_edges)", rows.shape)
        require(np.all(np.diff(edges) < 0), "machine.initial_configuration.lower_edges", "must strictly decrease",
                edges.tolist())
        for r, row in enumerate(rows):
            require(np.all(row >= smin) and np.all(row <= smax), f"machine.initial_configuration.q[{r}]",
                    f"outside the stroke limits [{np.round(smin, 3).tolist()}, {np.round(smax, 3).tolist()}]",
                    row.tolist())
        n_along = _num(d, "base.springs_along")
        require(float(n_along).is_integer() and n_along >= 2, "machine.base.springs_along", "must be an integer >= 2",
                n_along)
        tilt_limit = _num(d, "base.tilt_limit")
        require(tilt_limit < 1.0, "machine.base.tilt_limit", "must be < 1 rad", tilt_limit)
        gyration = np.array([_num(d, "base.pitch_gyration_radius"), _num(d, "base.roll_gyration_radius")])
        damping_ratio = _num(d, "base.damping_ratio")
        require(damping_ratio < 2.0, "machine.base.damping_ratio", "must be in (0, 2)", damping_ratio)
        ref_q = _vec(d, "base.reference_q", 3)
        require(np.all(ref_q >= smin) and np.all(ref_q <= smax), "machine.base.reference_q",
                "must lie inside the stroke limits", ref_q.tolist())
        params = cls(
            gravity=_num(d, "gravity"), speed_limits=speed, reference_length=ref, stroke_min=smin, stroke_max=smax,
            force_limits_kN=push, pull_force_limits_kN=pull, relief_override=override,
            boom_foot=_vec(d, f"{g}.boom_foot", 2), boom_cylinder_base=_vec(d, f"{g}.boom_cylinder_base", 2),
            boom_cylinder_rod=_local(_vec(d, f"{g}.boom.cylinder_rod_pin", 2)), boom_arm_pin=np.array([lb, 0.0]),
            boom_arm_cylinder_base=_local(_vec(d, f"{g}.boom.arm_cylinder_base_pin", 2)),
            arm_cylinder_rod=_local(_vec(d, f"{g}.arm.cylinder_rod_pin", 2)), arm_bucket_pin=np.array([la, 0.0]),
            arm_bucket_cylinder_base=_local(_vec(d, f"{g}.arm.bucket_cylinder_base_pin", 2)),
            arm_rocker_pivot=_local(_vec(d, f"{g}.arm.rocker_pivot", 2)),
            rocker_length=_num(d, f"{g}.bucket_linkage.rocker_length"),
            link_length=_num(d, f"{g}.bucket_linkage.link_length"),
            bucket_link_pin=_local(_vec(d, f"{g}.bucket.link_pin", 2)),
            tip_radius=_num(d, f"{g}.bucket.tip_radius"), bucket_width=_num(d, f"{g}.bucket.width"),
            branches=branches, link_mass=masses,
            link_cog=np.stack([_local(_vec(d, f"cog.{n}", 2)) for n in CYLINDERS]),
            operating_weight=w, rest_cog_x=_num(d, "base.rest_cog_x", positive=False),
            ground_z=_num(d, "base.ground_z", positive=False), track_length=_num(d, "base.track_length"),
            track_gauge=_num(d, "base.track_gauge"), shoe_width=_num(d, "base.shoe_width"),
            subgrade_modulus=_num(d, "base.subgrade_modulus"), springs_along=int(n_along), tilt_limit=tilt_limit,
            reference_q=ref_q, tilt_reference=np.zeros(2), heave_reference=0.0, base_inertia=w * gyration**2,
            base_damping_ratio=damping_ratio, table_lower_edges=edges, table_q=rows)
        require(params.shoe_width < params.track_gauge, "machine.base.shoe_width", "must be < track_gauge",
                params.shoe_width)
        exc = Excavator(params)
        # the linkage must assemble (every triangle closes) over the whole stroke box
        for q in np.stack(np.meshgrid(*[np.linspace(smin[i], smax[i], 5) for i in range(3)]), -1).reshape(-1, 3):
            if not exc.forward_kinematics(q)["valid"]:
                raise ConfigError(f"machine.geometry: the linkage does not assemble at q={np.round(q, 3).tolist()} "
                                  "(a cylinder is too short/long for its triangle)")
        raw = exc.support_tilt_raw(*exc.support_loads(ref_q, np.zeros(3), np.zeros(3)))
        require(not raw[2], "machine.base", "the unloaded machine tips over at reference_q (check rest_cog_x)")
        return dataclasses.replace(params, tilt_reference=np.array(raw[:2]), heave_reference=float(raw[3]))

    # ---------------------------------------------------------------- table and helpers
    def initial_q_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower_edges (K-1,) descending, q rows (K, 3)) of the appendix-A start table."""
        return self.table_lower_edges.copy(), self.table_q.copy()

    def initial_q_for_rock_x(self, rock_x: np.ndarray) -> np.ndarray:
        """Appendix-A start configuration (n, 3) for rock x positions (n,): row k for edges[k] <= x < edges[k-1]."""
        x = np.asarray(rock_x, dtype=np.float64).reshape(-1)
        idx = (x[:, None] < self.table_lower_edges[None, :]).sum(-1)
        return self.table_q[idx].copy()

    def bucket_mesh_kwargs(self) -> dict:
        """Arguments for ``rockrl.sim.geometry.make_bucket_mesh`` so the mesh matches this machine's bucket."""
        return {"width": self.bucket_width, "tip_radius": self.tip_radius}

    def to_warp(self) -> "ExcavatorModel":
        m = ExcavatorModel()
        v2 = lambda a: wp.vec2(float(a[0]), float(a[1]))  # noqa: E731
        v3 = lambda a: wp.vec3(float(a[0]), float(a[1]), float(a[2]))  # noqa: E731
        m.gravity = float(self.gravity)
        m.speed_limit = v3(self.speed_limits)
        m.reference_length = v3(self.reference_length)
        m.stroke_min, m.stroke_max = v3(self.stroke_min), v3(self.stroke_max)
        m.push_limit_kN, m.pull_limit_kN = v3(self.force_limits_kN), v3(self.pull_force_limits_kN)
        m.relief_override = float(self.relief_override)
        m.boom_foot, m.boom_cylinder_base = v2(self.boom_foot), v2(self.boom_cylinder_base)
        m.boom_cylinder_rod, m.boom_arm_pin = v2(self.boom_cylinder_rod), v2(self.boom_arm_pin)
        m.boom_arm_cylinder_base = v2(self.boom_arm_cylinder_base)
        m.arm_cylinder_rod, m.arm_bucket_pin = v2(self.arm_cylinder_rod), v2(self.arm_bucket_pin)
        m.arm_bucket_cylinder_base, m.arm_rocker_pivot = v2(self.arm_bucket_cylinder_base), v2(self.arm_rocker_pivot)
        m.rocker_length, m.link_length = float(self.rocker_length), float(self.link_length)
        m.bucket_link_pin, m.tip_radius = v2(self.bucket_link_pin), float(self.tip_radius)
        m.branches = wp.vec4(*[float(b) for b in self.branches])
        m.link_mass = v3(self.link_mass)
        m.boom_cog, m.arm_cog, m.bucket_cog = (v2(c) for c in self.link_cog)
        m.rest_mass, m.rest_cog_x, m.ground_z = float(self.rest_mass), float(self.rest_cog_x), float(self.ground_z)
        m.track_length, m.track_gauge, m.shoe_width = float(self.track_length), float(self.track_gauge), float(
            self.shoe_width)
        m.subgrade_modulus, m.springs_along = float(self.subgrade_modulus), int(self.springs_along)
        m.tilt_limit, m.tilt_reference = float(self.tilt_limit), v2(self.tilt_reference)
        m.heave_reference = float(self.heave_reference)
        m.base_mass = float(self.operating_weight)
        m.base_inertia = v2(self.base_inertia)
        m.base_damping = v3(self.base_damping())
        return m

    def base_damping(self) -> np.ndarray:
        """Modal dashpots (heave N s/m, pitch and roll N m s/rad) on the body's generalised velocities: damping
        ratio ``base_damping_ratio`` for each mode with every track spring in contact (c = 2 zeta sqrt(K M))."""
        x, y, k = Excavator(self).track_springs()
        stiffness = np.array([k * len(x), k * np.sum(x * x), k * np.sum(y * y)])
        inertia = np.array([self.operating_weight, *self.base_inertia])
        return 2.0 * self.base_damping_ratio * np.sqrt(stiffness * inertia)


# ------------------------------------------------------------------------------------------------------
# numpy reference implementation (float64): tests, rendering, host-side checks
# ------------------------------------------------------------------------------------------------------


def _angle(v: np.ndarray) -> float:
    return float(np.arctan2(-v[1], v[0]))


def _moment_y(r: np.ndarray, f: np.ndarray) -> float:
    """y-moment (N m) of planar force f (x, z) applied at r (x, z) relative to the axis."""
    return float(r[1] * f[0] - r[0] * f[1])


# planar helpers over a leading axis: points (n, 2) (or (2,), broadcast), angles and lengths (n,)


def _rot_batch(beta: np.ndarray, v: np.ndarray) -> np.ndarray:
    c, s = np.cos(beta), np.sin(beta)
    v = np.broadcast_to(v, (len(c), 2))
    return np.stack([v[:, 0] * c + v[:, 1] * s, -v[:, 0] * s + v[:, 1] * c], -1)


def _swirl_batch(r: np.ndarray) -> np.ndarray:
    return np.stack([r[:, 1], -r[:, 0]], -1)


def _angle_batch(v: np.ndarray) -> np.ndarray:
    return np.arctan2(-v[:, 1], v[:, 0])


def _apex_batch(pivot, anchor, r_pivot, r_anchor, branch):
    """Points X with |X - pivot| = r_pivot, |X - anchor| = r_anchor, on side ``branch`` of pivot->anchor, for n
    triangles: pivot, anchor (n, 2) or (2,), r_anchor (n,) -> X (n, 2), d(angle of X - pivot)/d r_anchor (n,),
    closes (n,) bool."""
    d = np.broadcast_to(anchor - pivot, (len(r_anchor), 2))
    dl = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    dh = d / dl[:, None]
    c = (r_pivot**2 + dl**2 - r_anchor**2) / (2 * r_pivot * dl)
    ok = np.abs(c) < 1.0
    c = np.clip(c, -1.0, 1.0)
    s = np.sqrt(np.maximum(1.0 - c * c, 1e-12))
    x = pivot + r_pivot * (c[:, None] * dh + branch * s[:, None] * _swirl_batch(dh))
    return x, branch * r_anchor / (r_pivot * dl * s), ok


class Excavator:
    """Numpy (float64) reference of the Warp functions below; also gives link polylines for rendering."""

    def __init__(self, params: ExcavatorParams):
        self.p = params

    def forward_kinematics(self, q) -> dict:
        """q (3,) -> dict of base-frame points (x, z), absolute link angles (rad, about +y), dtheta/dq (3,)
        (rad/m, each link relative to its parent), cylinder lengths and ``valid`` (every closure assembles):
        ``forward_kinematics_batch`` of one configuration."""
        k = self.forward_kinematics_batch(np.asarray(q, dtype=np.float64)[None])
        return {name: (v[0] if v[0].ndim else v[0].item()) for name, v in k.items()}

    def forward_kinematics_batch(self, q) -> dict:
        """q (n, 3) -> the fields of ``forward_kinematics`` for n configurations at once: points (n, 2), angles
        (n,), dtheta_dq and cylinder_length (n, 3), valid (n,) bool."""
        p = self.p
        q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
        n = len(q)
        length = p.reference_length + q
        br = p.branches
        foot = p.boom_foot
        rod1, k1, ok1 = _apex_batch(foot, p.boom_cylinder_base, np.linalg.norm(p.boom_cylinder_rod), length[:, 0],
                                    br[0])
        boom = _angle_batch(rod1 - foot) - _angle(p.boom_cylinder_rod)
        arm_pin = foot + _rot_batch(boom, p.boom_arm_pin)
        arm_cyl_base = foot + _rot_batch(boom, p.boom_arm_cylinder_base)
        rod2, k2, ok2 = _apex_batch(arm_pin, arm_cyl_base, np.linalg.norm(p.arm_cylinder_rod), length[:, 1], br[1])
        arm = _angle_batch(rod2 - arm_pin) - _angle(p.arm_cylinder_rod)
        bucket_pin = arm_pin + _rot_batch(arm, p.arm_bucket_pin)
        rocker_pivot = arm_pin + _rot_batch(arm, p.arm_rocker_pivot)
        bk_cyl_base = arm_pin + _rot_batch(arm, p.arm_bucket_cylinder_base)
        rocker_joint, kr, ok3 = _apex_batch(rocker_pivot, bk_cyl_base, p.rocker_length, length[:, 2], br[2])
        link_pin, _, ok4 = _apex_batch(bucket_pin, rocker_joint, np.linalg.norm(p.bucket_link_pin),
                                       np.full(n, p.link_length), br[3])
        alpha = _angle_batch(link_pin - bucket_pin) - _angle(p.bucket_link_pin)
        link = link_pin - rocker_joint
        sw_r, sw_p = _swirl_batch(rocker_joint - rocker_pivot), _swirl_batch(link_pin - bucket_pin)
        ratio = ((sw_r[:, 0] * link[:, 0] + sw_r[:, 1] * link[:, 1])
                 / (sw_p[:, 0] * link[:, 0] + sw_p[:, 1] * link[:, 1]))
        return dict(
            boom_foot=np.broadcast_to(foot, (n, 2)).copy(),
            boom_cylinder_base=np.broadcast_to(p.boom_cylinder_base, (n, 2)).copy(), boom_cylinder_rod=rod1,
            arm_pin=arm_pin, arm_cylinder_base=arm_cyl_base, arm_cylinder_rod=rod2, bucket_pin=bucket_pin,
            rocker_pivot=rocker_pivot, bucket_cylinder_base=bk_cyl_base, rocker_joint=rocker_joint,
            bucket_link_pin=link_pin, bucket_tip=bucket_pin + _rot_batch(alpha, np.array([p.tip_radius, 0.0])),
            boom_cog=foot + _rot_batch(boom, p.link_cog[0]), arm_cog=arm_pin + _rot_batch(arm, p.link_cog[1]),
            bucket_cog=bucket_pin + _rot_batch(alpha, p.link_cog[2]),
            boom_angle=boom, arm_angle=arm, bucket_angle=alpha, dtheta_dq=np.stack([k1, k2, kr * ratio], -1),
            cylinder_length=length, valid=ok1 & ok2 & ok3 & ok4)

    def jacobian_batch(self, q=None, fk: dict | None = None) -> np.ndarray:
        """``jacobian`` for n configurations: (n, 3, 3); from ``fk`` (a ``forward_kinematics_batch`` result)
        when given, else from q (n, 3)."""
        k = self.forward_kinematics_batch(q) if fk is None else fk
        kq = k["dtheta_dq"]
        j = np.zeros((len(kq), 3, 3))
        j[:, :2, 0] = kq[:, 0, None] * _swirl_batch(k["bucket_pin"] - k["boom_foot"])
        j[:, :2, 1] = kq[:, 1, None] * _swirl_batch(k["bucket_pin"] - k["arm_pin"])
        j[:, 2] = kq
        return j

    def bucket_pose(self, q) -> tuple[np.ndarray, float]:
        """(bucket pin (x, 0, z), alpha): frame B = translation(pin) * R_y(alpha)."""
        k = self.forward_kinematics(q)
        return np.array([k["bucket_pin"][0], 0.0, k["bucket_pin"][1]]), k["bucket_angle"]

    def jacobian(self, q) -> np.ndarray:
        """d(pin_x, pin_z, alpha)/dq (3, 3), analytic: ``jacobian_batch`` of one configuration."""
        return self.jacobian_batch(np.asarray(q, dtype=np.float64)[None])[0]

    def bucket_velocity(self, q, q_speed) -> tuple[np.ndarray, np.ndarray]:
        """(pin linear velocity (3,), angular velocity (3,)) in the base frame for cylinder speeds q_speed."""
        v = self.jacobian(q) @ np.asarray(q_speed, dtype=np.float64)
        return np.array([v[0], 0.0, v[1]]), np.array([0.0, v[2], 0.0])

    def cylinder_forces_kN(self, q, bucket_force, bucket_moment_about_pin) -> np.ndarray:
        """Static cylinder forces (kN, + = pushing) holding link gravity + the bucket contact wrench (base frame,
        force (3,) N at the pin, moment (3,) N m about the pin; only f_x, f_z, m_y act on the planar chain)."""
        k = self.forward_kinematics(q)
        f = np.asarray(bucket_force, dtype=np.float64)[[0, 2]]
        my = float(np.asarray(bucket_moment_about_pin, dtype=np.float64)[1])
        w = -self.p.gravity * self.p.link_mass
        grav = [np.array([0.0, wi]) for wi in w]
        p_pin, a_pin = k["bucket_pin"], k["arm_pin"]
        tau3 = _moment_y(k["bucket_cog"] - p_pin, grav[2]) + my
        tau2 = (_moment_y(k["arm_cog"] - a_pin, grav[1]) + _moment_y(k["bucket_cog"] - a_pin, grav[2])
                + _moment_y(p_pin - a_pin, f) + my)
        foot = k["boom_foot"]
        tau1 = (_moment_y(k["boom_cog"] - foot, grav[0]) + _moment_y(k["arm_cog"] - foot, grav[1])
                + _moment_y(k["bucket_cog"] - foot, grav[2]) + _moment_y(p_pin - foot, f) + my)
        return -np.array([tau1, tau2, tau3]) * k["dtheta_dq"] / 1e3

    def actuate(self, q, q_speed_cmd, prev_force_kN, dt, spring_rate_kN=None, damper_rate_kN=None,
                prev_speed=None, cross_spring_kN=None, cross_damper_kN=None,
                cross_sweeps: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(q_new, executed speed) of one step of the cylinders: speed limits, relief valves (module docstring),
        stroke ends. ``prev_force_kN``: each cylinder's load of the last step (kN); ``spring_rate_kN``,
        ``damper_rate_kN``: its response to the cylinder's own speed over one step, spring part K dt and dashpot part
        C (kN s/m; None: 0, the explicit characteristic); ``prev_speed``: the speed (m/s) that load was met at
        (None: 0). ``cross_sweeps`` > 0: each load's response to the other cylinders' speeds too
        (``cross_spring_kN`` / ``cross_damper_kN`` (3, 3), [i, j] load i per speed j, kN s/m; the diagonal is not
        read), solved by that many Gauss-Seidel sweeps over the cylinders; cylinder by cylinder, in the Warp actuate's
        order."""
        p = self.p
        q = np.asarray(q, dtype=np.float64)
        cmd = np.clip(np.asarray(q_speed_cmd, dtype=np.float64), -p.speed_limits, p.speed_limits)
        f = np.asarray(prev_force_kN, dtype=np.float64)
        zero = np.zeros(3)
        k_dt = zero if spring_rate_kN is None else np.asarray(spring_rate_kN, dtype=np.float64)
        c = zero if damper_rate_kN is None else np.asarray(damper_rate_kN, dtype=np.float64)
        v_prev = zero if prev_speed is None else np.asarray(prev_speed, dtype=np.float64)
        kx = np.zeros((3, 3)) if cross_spring_kN is None else np.asarray(cross_spring_kN, dtype=np.float64)
        cx = np.zeros((3, 3)) if cross_damper_kN is None else np.asarray(cross_damper_kN, dtype=np.float64)
        push, pull, o = p.force_limits_kN, p.pull_force_limits_kN, p.relief_override
        lo, hi = p.stroke_min, p.stroke_max
        q_new = np.clip(q + cmd * dt, lo, hi)
        v_est = (q_new - q) / dt  # each cylinder's executed speed as the sweeps have it: the others' motion
        for _ in range(max(int(cross_sweeps), 1)):
            for i in range(3):
                vmax, v = p.speed_limits[i], cmd[i]
                spring = max(k_dt[i], 0.0)  # >= 0, so 1 + G S > 0 (the Warp actuate says why)
                rate = max(k_dt[i] + c[i], spring)
                f_cmd = f[i] + spring * v_prev[i] + rate * (v - v_prev[i])  # the load after this step at the command
                if cross_sweeps > 0:
                    for j in range(3):
                        if j != i:
                            f_cmd += kx[i, j] * v_prev[j] + (kx[i, j] + cx[i, j]) * (v_est[j] - v_prev[j])
                crack_push, crack_pull = push[i] / (1.0 + o), pull[i] / (1.0 + o)
                if f_cmd > crack_push:
                    g = vmax / (push[i] - crack_push)
                    v = np.clip(v - g * (f_cmd - crack_push) / (1.0 + g * rate), -vmax, vmax)
                elif f_cmd < -crack_pull:
                    g = vmax / (pull[i] - crack_pull)
                    v = np.clip(v + g * (-crack_pull - f_cmd) / (1.0 + g * rate), -vmax, vmax)
                q_new[i] = np.clip(q[i] + v * dt, lo[i], hi[i])
                v_est[i] = (q_new[i] - q[i]) / dt
        return q_new, (q_new - q) / dt

    # ---------------------------------------------------------------- base
    def track_springs(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Spring positions x (n,), y (n,) on the ground plane and the stiffness of each (N/m)."""
        p = self.p
        n = p.springs_along
        xs = -0.5 * p.track_length + (np.arange(n) + 0.5) * p.track_length / n
        ys = np.array([s * 0.5 * p.track_gauge + c * 0.25 * p.shoe_width for s in (-1, 1) for c in (-1, 1)])
        x, y = np.meshgrid(xs, ys, indexing="ij")
        return x.ravel(), y.ravel(), p.subgrade_modulus * (p.track_length / n) * (0.5 * p.shoe_width)

    def support_loads(self, q, bucket_force, bucket_moment_about_pin) -> tuple[float, float, float]:
        """(F_z N, M_y N m, M_x N m) of everything the tracks carry, about the ground point under the swing pin."""
        p = self.p
        k = self.forward_kinematics(q)
        g = p.gravity
        o = np.array([0.0, 0.0, p.ground_z])
        to3 = lambda v: np.array([v[0], 0.0, v[1]])  # noqa: E731
        pts = [np.array([p.rest_cog_x, 0.0, 0.0]), to3(k["boom_cog"]), to3(k["arm_cog"]), to3(k["bucket_cog"])]
        masses = [p.rest_mass, *p.link_mass]
        force = np.asarray(bucket_force, dtype=np.float64)
        fz = force[2] - g * sum(masses)
        mom = np.asarray(bucket_moment_about_pin, dtype=np.float64) + np.cross(to3(k["bucket_pin"]) - o, force)
        for r, m in zip(pts, masses):
            mom = mom + np.cross(r - o, np.array([0.0, 0.0, -g * m]))
        return float(fz), float(mom[1]), float(mom[0])

    def support_tilt_raw(self, fz, my, mx, iterations: int = 30) -> tuple[float, float, bool, float]:
        """Absolute (pitch, roll, tipped, heave) of the machine on its one-sided track springs under loads
        (F_z, M_y, M_x); heave (m, + = up) is the vertical displacement of the ground point under the swing pin."""
        p = self.p
        x, y, k = self.track_springs()
        weight = -fz
        lim = p.tilt_limit
        if weight <= 0:
            return float(np.sign(my) * lim), float(np.sign(mx) * lim), True, np.nan
        # no equilibrium when the centre of pressure leaves the support polygon: the machine tips
        x_cop, y_cop = my / weight, -mx / weight
        out_x, out_y = abs(x_cop) >= x.max(), abs(y_cop) >= y.max()
        if out_x or out_y:
            return float(np.sign(my) * lim * out_x), float(np.sign(mx) * lim * out_y), True, np.nan
        jac = np.stack([-np.ones_like(x), x, -y], 1)  # d(compression)/d(heave, pitch, roll)

        def potential(u):
            d = np.maximum(jac @ u, 0.0)
            return 0.5 * k * np.sum(d * d) - (fz * u[0] + my * u[1] + mx * u[2])

        u = np.zeros(3)
        for _ in range(iterations):
            d = jac @ u
            act = d >= 0.0
            grad = k * (jac[act].T @ d[act]) - np.array([fz, my, mx])
            hess = k * (jac[act].T @ jac[act]) + 1e-9 * k * len(x) * np.eye(3)
            step = -np.linalg.solve(hess, grad)
            t, e0 = 1.0, potential(u)
            while potential(u + t * step) > e0 + 1e-12 * abs(e0) and t > 1e-3:
                t *= 0.5
            u = u + t * step
            if np.abs(t * step).max() < 1e-12:
                break
        return float(u[1]), float(u[2]), False, float(u[0])

    def base_tilt(self, q, bucket_force, bucket_moment_about_pin) -> np.ndarray:
        """(pitch, roll) rad relative to the unloaded machine at reference_q; saturates at tilt_limit."""
        th, ph, tipped, _ = self.support_tilt_raw(*self.support_loads(q, bucket_force, bucket_moment_about_pin))
        if not tipped:
            th, ph = th - self.p.tilt_reference[0], ph - self.p.tilt_reference[1]
        return np.clip(np.array([th, ph]), -self.p.tilt_limit, self.p.tilt_limit)

    def reach_at_ground(self, ground_z: float | None = None) -> float:
        """Max horizontal distance (m) from the swing axis to the bucket tip on the ground plane over the stroke
        box (spec-sheet "reach at ground level"): bisection on the boom stroke for each arm/bucket stroke pair."""
        p = self.p
        zg = p.ground_z if ground_z is None else ground_z
        best = 0.0
        tip_z = lambda q: self.forward_kinematics(q)["bucket_tip"][1] - zg  # noqa: E731
        for q2 in np.linspace(p.stroke_min[1], p.stroke_max[1], 8):
            for q3 in np.linspace(p.stroke_min[2], p.stroke_max[2], 16):
                lo, hi = p.stroke_min[0], p.stroke_max[0]
                z_lo = tip_z(np.array([lo, q2, q3]))
                if z_lo * tip_z(np.array([hi, q2, q3])) > 0:
                    continue
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    z_mid = tip_z(np.array([mid, q2, q3]))
                    if z_mid * z_lo > 0:
                        lo, z_lo = mid, z_mid
                    else:
                        hi = mid
                best = max(best, -self.forward_kinematics(np.array([lo, q2, q3]))["bucket_tip"][0])
        return best

    def max_digging_depth(self, ground_z: float | None = None) -> float:
        """Deepest bucket-tip position below the ground plane (m) over the stroke box (boom fully down)."""
        p = self.p
        zg = p.ground_z if ground_z is None else ground_z
        lowest = min(self.forward_kinematics(np.array([p.stroke_min[0], q2, q3]))["bucket_tip"][1]
                     for q2 in np.linspace(p.stroke_min[1], p.stroke_max[1], 24)
                     for q3 in np.linspace(p.stroke_min[2], p.stroke_max[2], 24))
        return zg - lowest

    def link_polylines(self, q) -> dict[str, np.ndarray]:
        """Side-view polylines (n, 2) of (x, z) per part, for rendering."""
        k = self.forward_kinematics(q)
        return {
            "boom": np.stack([k["boom_foot"], k["boom_cylinder_rod"], k["arm_cylinder_base"], k["arm_pin"]]),
            "arm": np.stack([k["arm_cylinder_rod"], k["arm_pin"], k["bucket_cylinder_base"], k["arm_pin"],
                             k["rocker_pivot"], k["bucket_pin"]]),
            "bucket": np.stack([k["bucket_link_pin"], k["bucket_pin"], k["bucket_tip"]]),
            "boom_cylinder": np.stack([k["boom_cylinder_base"], k["boom_cylinder_rod"]]),
            "arm_cylinder": np.stack([k["arm_cylinder_base"], k["arm_cylinder_rod"]]),
            "bucket_cylinder": np.stack([k["bucket_cylinder_base"], k["rocker_joint"]]),
            "bucket_linkage": np.stack([k["rocker_pivot"], k["rocker_joint"], k["bucket_link_pin"]]),
        }


# ------------------------------------------------------------------------------------------------------
# Warp (float32; same algorithms as the numpy reference, no allocation, graph-capturable)
# ------------------------------------------------------------------------------------------------------


@wp.struct
class ExcavatorModel:
    gravity: float
    speed_limit: wp.vec3
    reference_length: wp.vec3
    stroke_min: wp.vec3
    stroke_max: wp.vec3
    push_limit_kN: wp.vec3
    pull_limit_kN: wp.vec3
    relief_override: float
    boom_foot: wp.vec2
    boom_cylinder_base: wp.vec2
    boom_cylinder_rod: wp.vec2
    boom_arm_pin: wp.vec2
    boom_arm_cylinder_base: wp.vec2
    arm_cylinder_rod: wp.vec2
    arm_bucket_pin: wp.vec2
    arm_bucket_cylinder_base: wp.vec2
    arm_rocker_pivot: wp.vec2
    rocker_length: float
    link_length: float
    bucket_link_pin: wp.vec2
    tip_radius: float
    branches: wp.vec4
    link_mass: wp.vec3
    boom_cog: wp.vec2
    arm_cog: wp.vec2
    bucket_cog: wp.vec2
    rest_mass: float
    rest_cog_x: float
    ground_z: float
    track_length: float
    track_gauge: float
    shoe_width: float
    subgrade_modulus: float
    springs_along: int
    tilt_limit: float
    tilt_reference: wp.vec2
    heave_reference: float
    base_mass: float
    base_inertia: wp.vec2
    base_damping: wp.vec3


@wp.struct
class ManipulatorPose:
    """Planar pose of the manipulator (base frame): absolute link angles, pins, dtheta/dq (rad/m)."""

    boom_angle: float
    arm_angle: float
    bucket_angle: float
    arm_pin: wp.vec2
    bucket_pin: wp.vec2
    dtheta_dq: wp.vec3
    valid: float


@wp.struct
class ActuatorResult:
    q: wp.vec3        # m, after one step
    q_speed: wp.vec3  # m/s, actually executed


@wp.func
def planar_rotate(beta: float, v: wp.vec2):
    c = wp.cos(beta)
    s = wp.sin(beta)
    return wp.vec2(v[0] * c + v[1] * s, -v[0] * s + v[1] * c)


@wp.func
def planar_swirl(r: wp.vec2):
    """Velocity of r for a unit rotation rate about +y."""
    return wp.vec2(r[1], -r[0])


@wp.func
def planar_angle(v: wp.vec2):
    return wp.atan2(-v[1], v[0])


@wp.func
def moment_y(r: wp.vec2, f: wp.vec2):
    return r[1] * f[0] - r[0] * f[1]


@wp.func
def triangle_apex(pivot: wp.vec2, anchor: wp.vec2, r_pivot: float, r_anchor: float, branch: float):
    """Apex X of the triangle (pivot, anchor, X); returns X, d(angle(X - pivot))/d r_anchor, closes (1/0)."""
    d = anchor - pivot
    dl = wp.length(d)
    dh = d / dl
    c = (r_pivot * r_pivot + dl * dl - r_anchor * r_anchor) / (2.0 * r_pivot * dl)
    ok = float(1.0)
    if wp.abs(c) >= 1.0:
        ok = 0.0
    c = wp.clamp(c, -1.0, 1.0)
    s = wp.sqrt(wp.max(1.0 - c * c, 1.0e-12))
    x = pivot + r_pivot * (c * dh + branch * s * planar_swirl(dh))
    return x, branch * r_anchor / (r_pivot * dl * s), ok


@wp.func
def forward_kinematics(m: ExcavatorModel, q: wp.vec3):
    length = m.reference_length + q
    foot = m.boom_foot
    rod1, k1, ok1 = triangle_apex(foot, m.boom_cylinder_base, wp.length(m.boom_cylinder_rod), length[0],
                                  m.branches[0])
    boom = planar_angle(rod1 - foot) - planar_angle(m.boom_cylinder_rod)
    arm_pin = foot + planar_rotate(boom, m.boom_arm_pin)
    arm_cyl_base = foot + planar_rotate(boom, m.boom_arm_cylinder_base)
    rod2, k2, ok2 = triangle_apex(arm_pin, arm_cyl_base, wp.length(m.arm_cylinder_rod), length[1], m.branches[1])
    arm = planar_angle(rod2 - arm_pin) - planar_angle(m.arm_cylinder_rod)
    bucket_pin = arm_pin + planar_rotate(arm, m.arm_bucket_pin)
    rocker_pivot = arm_pin + planar_rotate(arm, m.arm_rocker_pivot)
    bk_cyl_base = arm_pin + planar_rotate(arm, m.arm_bucket_cylinder_base)
    joint, kr, ok3 = triangle_apex(rocker_pivot, bk_cyl_base, m.rocker_length, length[2], m.branches[2])
    link_pin, kl, ok4 = triangle_apex(bucket_pin, joint, wp.length(m.bucket_link_pin), m.link_length, m.branches[3])
    link = link_pin - joint
    ratio = wp.dot(planar_swirl(joint - rocker_pivot), link) / wp.dot(planar_swirl(link_pin - bucket_pin), link)
    pose = ManipulatorPose()
    pose.boom_angle = boom
    pose.arm_angle = arm
    pose.bucket_angle = planar_angle(link_pin - bucket_pin) - planar_angle(m.bucket_link_pin)
    pose.arm_pin = arm_pin
    pose.bucket_pin = bucket_pin
    pose.dtheta_dq = wp.vec3(k1, k2, kr * ratio)
    pose.valid = ok1 * ok2 * ok3 * ok4
    return pose


@wp.func
def bucket_pose(m: ExcavatorModel, q: wp.vec3):
    """Frame B in the base frame: translation to the bucket pin, rotation alpha about +y."""
    pose = forward_kinematics(m, q)
    return wp.transform(wp.vec3(pose.bucket_pin[0], 0.0, pose.bucket_pin[1]),
                        wp.quat_from_axis_angle(wp.vec3(0.0, 1.0, 0.0), pose.bucket_angle))


@wp.func
def bucket_jacobian(m: ExcavatorModel, q: wp.vec3):
    """d(pin_x, pin_z, alpha)/dq as rows of a mat33."""
    pose = forward_kinematics(m, q)
    k = pose.dtheta_dq
    c1 = k[0] * planar_swirl(pose.bucket_pin - m.boom_foot)
    c2 = k[1] * planar_swirl(pose.bucket_pin - pose.arm_pin)
    return wp.mat33(c1[0], c2[0], 0.0, c1[1], c2[1], 0.0, k[0], k[1], k[2])


@wp.func
def bucket_velocity(m: ExcavatorModel, q: wp.vec3, q_speed: wp.vec3):
    """Bucket twist in the base frame: spatial_vector(angular (0, w_y, 0), linear pin velocity)."""
    v = bucket_jacobian(m, q) * q_speed
    return wp.spatial_vector(wp.vec3(0.0, v[2], 0.0), wp.vec3(v[0], 0.0, v[1]))


@wp.func
def cylinder_forces_kN(m: ExcavatorModel, q: wp.vec3, bucket_force: wp.vec3, bucket_moment_about_pin: wp.vec3):
    """Static cylinder forces (kN, + = pushing) for link gravity + the bucket contact wrench (base frame)."""
    pose = forward_kinematics(m, q)
    f = wp.vec2(bucket_force[0], bucket_force[2])
    my = bucket_moment_about_pin[1]
    w_boom = wp.vec2(0.0, -m.gravity * m.link_mass[0])
    w_arm = wp.vec2(0.0, -m.gravity * m.link_mass[1])
    w_bucket = wp.vec2(0.0, -m.gravity * m.link_mass[2])
    p = pose.bucket_pin
    a = pose.arm_pin
    foot = m.boom_foot
    boom_cog = foot + planar_rotate(pose.boom_angle, m.boom_cog)
    arm_cog = a + planar_rotate(pose.arm_angle, m.arm_cog)
    bucket_cog = p + planar_rotate(pose.bucket_angle, m.bucket_cog)
    tau3 = moment_y(bucket_cog - p, w_bucket) + my
    tau2 = moment_y(arm_cog - a, w_arm) + moment_y(bucket_cog - a, w_bucket) + moment_y(p - a, f) + my
    tau1 = (moment_y(boom_cog - foot, w_boom) + moment_y(arm_cog - foot, w_arm) + moment_y(bucket_cog - foot, w_bucket)
            + moment_y(p - foot, f) + my)
    k = pose.dtheta_dq
    return wp.vec3(-tau1 * k[0], -tau2 * k[1], -tau3 * k[2]) * 1.0e-3


@wp.func
def actuate(m: ExcavatorModel, q: wp.vec3, q_speed_cmd: wp.vec3, prev_force_kN: wp.vec3, spring_rate_kN: wp.vec3,
            damper_rate_kN: wp.vec3, prev_speed: wp.vec3, dt: float, cross_spring_kN: wp.mat33,
            cross_damper_kN: wp.mat33, cross_sweeps: int):
    """One step of the cylinders (Excavator.actuate; module docstring): speed limits, relief valves solved with the
    load's response to each cylinder's own speed (spring part K dt, dashpot part C; kN s/m), from ``prev_force_kN``
    (kN) met at ``prev_speed`` (m/s), stroke ends. ``cross_sweeps`` > 0 adds the response of each cylinder's load to
    the other cylinders' speeds (``cross_*_kN`` [i, j]: load i per speed j; the diagonal is not read), solved by that
    many Gauss-Seidel sweeps over the cylinders (module docstring, "Relief valves"); 0: each on its own (bitwise the
    solve without them)."""
    q_new = wp.vec3(0.0)
    v_est = wp.vec3(0.0)  # each cylinder's executed speed as the sweeps have it (m/s): the others' motion
    if cross_sweeps > 0:
        for j in range(3):
            vj = wp.clamp(q_speed_cmd[j], -m.speed_limit[j], m.speed_limit[j])
            v_est[j] = (wp.clamp(q[j] + vj * dt, m.stroke_min[j], m.stroke_max[j]) - q[j]) / dt
    for sweep in range(wp.max(cross_sweeps, 1)):
        for i in range(3):
            vmax = m.speed_limit[i]
            v = wp.clamp(q_speed_cmd[i], -vmax, vmax)
            v_prev = prev_speed[i]
            # a contact's share is negative where its friction eases this cylinder's motion: the sum is kept >= 0 so
            # that the solve below never divides by (1 + G S) <= 0
            spring = wp.max(spring_rate_kN[i], 0.0)
            rate = wp.max(spring_rate_kN[i] + damper_rate_kN[i], spring)
            # the load after this step at the commanded speed
            f_cmd = prev_force_kN[i] + spring * v_prev + rate * (v - v_prev)
            if cross_sweeps > 0:  # and what the other cylinders' motion over the step adds to it
                for j in range(3):
                    if j != i:
                        k_ij = cross_spring_kN[i, j]
                        f_cmd = f_cmd + k_ij * prev_speed[j] + (k_ij + cross_damper_kN[i, j]) * (v_est[j] - prev_speed[j])
            push = m.push_limit_kN[i]
            pull = m.pull_limit_kN[i]
            crack_push = push / (1.0 + m.relief_override)
            crack_pull = pull / (1.0 + m.relief_override)
            if f_cmd > crack_push:  # cap-end relief open
                g = vmax / (push - crack_push)
                v = wp.clamp(v - g * (f_cmd - crack_push) / (1.0 + g * rate), -vmax, vmax)
            elif f_cmd < -crack_pull:  # annulus relief open
                g = vmax / (pull - crack_pull)
                v = wp.clamp(v + g * (-crack_pull - f_cmd) / (1.0 + g * rate), -vmax, vmax)
            q_new[i] = wp.clamp(q[i] + v * dt, m.stroke_min[i], m.stroke_max[i])
            v_est[i] = (q_new[i] - q[i]) / dt
    res = ActuatorResult()
    res.q = q_new
    res.q_speed = (q_new - q) / dt
    return res


@wp.func
def support_loads(m: ExcavatorModel, q: wp.vec3, bucket_force: wp.vec3, bucket_moment_about_pin: wp.vec3):
    """(F_z, M_y, M_x) the tracks carry (N, N m), about the ground point under the swing pin."""
    pose = forward_kinematics(m, q)
    g = m.gravity
    o = wp.vec3(0.0, 0.0, m.ground_z)
    boom_cog = m.boom_foot + planar_rotate(pose.boom_angle, m.boom_cog)
    arm_cog = pose.arm_pin + planar_rotate(pose.arm_angle, m.arm_cog)
    bucket_cog = pose.bucket_pin + planar_rotate(pose.bucket_angle, m.bucket_cog)
    mom = bucket_moment_about_pin + wp.cross(wp.vec3(pose.bucket_pin[0], 0.0, pose.bucket_pin[1]) - o, bucket_force)
    mom += wp.cross(wp.vec3(m.rest_cog_x, 0.0, 0.0) - o, wp.vec3(0.0, 0.0, -g * m.rest_mass))
    mom += wp.cross(wp.vec3(boom_cog[0], 0.0, boom_cog[1]) - o, wp.vec3(0.0, 0.0, -g * m.link_mass[0]))
    mom += wp.cross(wp.vec3(arm_cog[0], 0.0, arm_cog[1]) - o, wp.vec3(0.0, 0.0, -g * m.link_mass[1]))
    mom += wp.cross(wp.vec3(bucket_cog[0], 0.0, bucket_cog[1]) - o, wp.vec3(0.0, 0.0, -g * m.link_mass[2]))
    total_mass = m.rest_mass + m.link_mass[0] + m.link_mass[1] + m.link_mass[2]
    return wp.vec3(bucket_force[2] - g * total_mass, mom[1], mom[0])


@wp.func
def _spring_stiffness(m: ExcavatorModel):
    """N/m of each track spring: subgrade modulus x its share of the shoe area (Excavator.track_springs)."""
    return m.subgrade_modulus * (m.track_length / float(m.springs_along)) * (0.5 * m.shoe_width)


@wp.func
def _spring_point(m: ExcavatorModel, j: int):
    """Ground position (x, y) of track spring j: 4 rows (2 per shoe) x springs_along."""
    n = m.springs_along
    i = j % n
    row = j // n
    side = float(row / 2) * 2.0 - 1.0
    col = float(row % 2) * 2.0 - 1.0
    x = -0.5 * m.track_length + (float(i) + 0.5) * m.track_length / float(n)
    return wp.vec2(x, side * 0.5 * m.track_gauge + col * 0.25 * m.shoe_width)


@wp.func
def _support_potential(m: ExcavatorModel, u: wp.vec3, load: wp.vec3, k: float):
    e = float(0.0)
    for j in range(4 * m.springs_along):
        s = _spring_point(m, j)
        d = wp.max(-u[0] + s[0] * u[1] - s[1] * u[2], 0.0)
        e += 0.5 * k * d * d
    return e - wp.dot(load, u)


@wp.func
def support_equilibrium(m: ExcavatorModel, load: wp.vec3):
    """Absolute static (heave, pitch, roll, tipped) on the one-sided track springs for load = (F_z, M_y, M_x)."""
    lim = m.tilt_limit
    n_springs = 4 * m.springs_along
    x_edge = 0.5 * m.track_length - 0.5 * m.track_length / float(m.springs_along)
    y_edge = 0.5 * m.track_gauge + 0.25 * m.shoe_width
    weight = -load[0]
    if weight <= 0.0:
        return wp.vec4(0.0, wp.sign(load[1]) * lim, wp.sign(load[2]) * lim, 1.0)
    x_cop = load[1] / weight
    y_cop = -load[2] / weight
    if wp.abs(x_cop) >= x_edge or wp.abs(y_cop) >= y_edge:
        tx = float(0.0)
        ty = float(0.0)
        if wp.abs(x_cop) >= x_edge:
            tx = wp.sign(load[1]) * lim
        if wp.abs(y_cop) >= y_edge:
            ty = wp.sign(load[2]) * lim
        return wp.vec4(0.0, tx, ty, 1.0)
    k = _spring_stiffness(m)
    u = wp.vec3(0.0)
    done = int(0)
    for _it in range(30):
        if done == 1:
            continue
        grad = -load
        hess = wp.mat33(0.0)
        for j in range(n_springs):
            s = _spring_point(m, j)
            jac = wp.vec3(-1.0, s[0], -s[1])
            d = wp.dot(jac, u)
            if d >= 0.0:
                grad += k * d * jac
                hess += k * wp.outer(jac, jac)
        hess += wp.identity(3, dtype=float) * (1.0e-9 * k * float(n_springs))
        step = -(wp.inverse(hess) * grad)
        # backtracking on the convex spring potential: a full Newton step can overshoot an active-set change
        e0 = _support_potential(m, u, load, k)
        t = float(1.0)
        accepted = int(0)
        for _ls in range(10):
            if accepted == 0:
                if _support_potential(m, u + t * step, load, k) > e0 + 1.0e-6 * wp.abs(e0):
                    t *= 0.5
                else:
                    accepted = 1
        u = u + t * step
        if wp.abs(t * step[1]) < 1.0e-9 and wp.abs(t * step[2]) < 1.0e-9 and wp.abs(t * step[0]) < 1.0e-9:
            done = 1
    return wp.vec4(u[0], u[1], u[2], 0.0)


@wp.func
def support_tilt_raw(m: ExcavatorModel, load: wp.vec3):
    """Absolute (pitch, roll, tipped) on the one-sided track springs for load = (F_z, M_y, M_x)."""
    u = support_equilibrium(m, load)
    return wp.vec3(u[1], u[2], u[3])


@wp.func
def base_acceleration(m: ExcavatorModel, load: wp.vec3, u: wp.vec3, u_dot: wp.vec3):
    """d/dt of u_dot = (heave, pitch, roll) rates of the machine body on its one-sided track springs.

    Generalised force = load (F_z, M_y, M_x about the ground point under the swing pin) minus each compressed
    spring's force k d along its Jacobian (-1, x, -y), minus modal damping on the rates (ground and
    undercarriage losses); divided by the machine's mass and its pitch and roll inertia. Small angles (the
    springs' ground points do not move)."""
    k = _spring_stiffness(m)
    g = load - wp.cw_mul(m.base_damping, u_dot)
    for j in range(4 * m.springs_along):
        s = _spring_point(m, j)
        jac = wp.vec3(-1.0, s[0], -s[1])
        d = wp.dot(jac, u)
        if d > 0.0:
            g -= k * d * jac
    return wp.vec3(g[0] / m.base_mass, g[1] / m.base_inertia[0], g[2] / m.base_inertia[1])


@wp.func
def base_state_step(m: ExcavatorModel, load: wp.vec3, u: wp.vec3, u_dot: wp.vec3, dt: float):
    """One symplectic-Euler step of the machine body: returns (u_new, u_dot_new) as a spatial vector
    (top = u, bottom = u_dot). Pitch and roll stop at reference +- tilt_limit (tipped: held there)."""
    ud = u_dot + base_acceleration(m, load, u, u_dot) * dt
    un = u + ud * dt
    lim = m.tilt_limit
    for i in range(2):
        lo = m.tilt_reference[i] - lim
        hi = m.tilt_reference[i] + lim
        if un[i + 1] < lo or un[i + 1] > hi:
            un[i + 1] = wp.clamp(un[i + 1], lo, hi)
            ud[i + 1] = 0.0
    return wp.spatial_vector(un, ud)


@wp.func
def base_tilt(m: ExcavatorModel, q: wp.vec3, bucket_force: wp.vec3, bucket_moment_about_pin: wp.vec3):
    """(pitch, roll) rad relative to the unloaded machine at reference_q (pitch > 0: front up; roll > 0: +y
    side up); saturates at tilt_limit (tipping)."""
    raw = support_tilt_raw(m, support_loads(m, q, bucket_force, bucket_moment_about_pin))
    t = wp.vec2(raw[0], raw[1])
    if raw[2] == 0.0:
        t = t - m.tilt_reference
    lim = m.tilt_limit
    return wp.vec2(wp.clamp(t[0], -lim, lim), wp.clamp(t[1], -lim, lim))


# ------------------------------------------------------------------------------------------------------
# kernels
# ------------------------------------------------------------------------------------------------------


@wp.kernel
def excavator_control_step(
    model: ExcavatorModel,
    q_speed_cmd: wp.array(dtype=wp.vec3),      # m/s, commanded cylinder speeds
    cylinder_force_kN: wp.array(dtype=wp.vec3),  # kN, required forces of the previous step (relief valves)
    spring_rate_kN: wp.array(dtype=wp.vec3),   # kN s/m, their response to each cylinder's own speed: spring part,
    damper_rate_kN: wp.array(dtype=wp.vec3),   # and dashpot part (actuate)
    prev_speed: wp.array(dtype=wp.vec3),       # m/s, the speeds those forces were met at
    cross_spring_kN: wp.array(dtype=wp.mat33),  # kN s/m, [i, j]: load i per speed j (actuate's cross responses),
    cross_damper_kN: wp.array(dtype=wp.mat33),
    cross_sweeps: int,                          # 0: without them
    control_dt: float,
    q: wp.array(dtype=wp.vec3),                # in: q at step start; out: q at step end
    q_speed: wp.array(dtype=wp.vec3),          # out: executed speeds
    bucket_pose_start: wp.array(dtype=wp.transform),
    bucket_pose_end: wp.array(dtype=wp.transform),
    bucket_twist: wp.array(dtype=wp.spatial_vector),  # out: (angular, linear) at step start, base frame
):
    """Per env: actuate one control step and give the bucket motion the contact substeps need."""
    e = wp.tid()
    q0 = q[e]
    res = actuate(model, q0, q_speed_cmd[e], cylinder_force_kN[e], spring_rate_kN[e], damper_rate_kN[e],
                  prev_speed[e], control_dt, cross_spring_kN[e], cross_damper_kN[e], cross_sweeps)
    q[e] = res.q
    q_speed[e] = res.q_speed
    bucket_pose_start[e] = bucket_pose(model, q0)
    bucket_pose_end[e] = bucket_pose(model, res.q)
    bucket_twist[e] = bucket_velocity(model, q0, res.q_speed)


@wp.kernel
def excavator_loads_step(
    model: ExcavatorModel,
    q: wp.array(dtype=wp.vec3),
    bucket_force: wp.array(dtype=wp.vec3),     # N, mean contact force on the bucket, base frame
    bucket_moment: wp.array(dtype=wp.vec3),    # N m, mean contact moment about the bucket pin
    cylinder_force_kN: wp.array(dtype=wp.vec3),  # out
    pitch_roll: wp.array(dtype=wp.vec2),       # out, rad
):
    """Per env, after the contact substeps: cylinder forces and base tilt from the bucket wrench."""
    e = wp.tid()
    cylinder_force_kN[e] = cylinder_forces_kN(model, q[e], bucket_force[e], bucket_moment[e])
    pitch_roll[e] = base_tilt(model, q[e], bucket_force[e], bucket_moment[e])


@wp.kernel
def excavator_evaluate(
    model: ExcavatorModel,
    q: wp.array(dtype=wp.vec3),
    q_speed: wp.array(dtype=wp.vec3),
    bucket_force: wp.array(dtype=wp.vec3),
    bucket_moment: wp.array(dtype=wp.vec3),
    pose_out: wp.array(dtype=wp.transform),
    jacobian_out: wp.array(dtype=wp.mat33),
    twist_out: wp.array(dtype=wp.spatial_vector),
    force_out: wp.array(dtype=wp.vec3),
    tilt_out: wp.array(dtype=wp.vec2),
    valid_out: wp.array(dtype=float),
):
    """Test/inspection wrapper: every Warp function of this module for a batch of inputs."""
    i = wp.tid()
    pose_out[i] = bucket_pose(model, q[i])
    jacobian_out[i] = bucket_jacobian(model, q[i])
    twist_out[i] = bucket_velocity(model, q[i], q_speed[i])
    force_out[i] = cylinder_forces_kN(model, q[i], bucket_force[i], bucket_moment[i])
    tilt_out[i] = base_tilt(model, q[i], bucket_force[i], bucket_moment[i])
    valid_out[i] = forward_kinematics(model, q[i]).valid


@wp.kernel
def base_dynamics_run(
    model: ExcavatorModel,
    q: wp.array(dtype=wp.vec3),
    bucket_force: wp.array(dtype=wp.vec3),
    bucket_moment: wp.array(dtype=wp.vec3),
    dt: float,
    steps: int,
    u: wp.array(dtype=wp.vec3),
    u_dot: wp.array(dtype=wp.vec3),
    pitch_history: wp.array2d(dtype=float),
):
    """Test wrapper: ``steps`` substeps of the machine body under a constant load, from (u, u_dot)."""
    i = wp.tid()
    load = support_loads(model, q[i], bucket_force[i], bucket_moment[i])
    ui = u[i]
    udi = u_dot[i]
    for t in range(steps):
        st = base_state_step(model, load, ui, udi, dt)
        ui = wp.spatial_top(st)
        udi = wp.spatial_bottom(st)
        pitch_history[i, t] = ui[1]
    u[i] = ui
    u_dot[i] = udi


def evaluate_warp(model: ExcavatorModel, q, q_speed=None, bucket_force=None, bucket_moment=None,
                  device: str = "cpu") -> dict[str, np.ndarray]:
    """Run ``excavator_evaluate`` on numpy inputs (n, 3); returns numpy outputs (tests, host checks)."""
    q = np.asarray(q, dtype=np.float32).reshape(-1, 3)
    n = len(q)
    z = np.zeros((n, 3), np.float32)
    arr = lambda a: wp.array(np.asarray(a if a is not None else z, np.float32).reshape(n, 3),  # noqa: E731
                             dtype=wp.vec3, device=device)
    out = dict(pose=wp.zeros(n, wp.transform, device=device), jacobian=wp.zeros(n, wp.mat33, device=device),
               twist=wp.zeros(n, wp.spatial_vector, device=device), force_kN=wp.zeros(n, wp.vec3, device=device),
               tilt=wp.zeros(n, wp.vec2, device=device), valid=wp.zeros(n, float, device=device))
    wp.launch(excavator_evaluate, n, device=device,
              inputs=[model, arr(q), arr(q_speed), arr(bucket_force), arr(bucket_moment)],
              outputs=list(out.values()))
    return {k: v.numpy() for k, v in out.items()}
