"""World coupling tests (CPU, sim=ci): rock rigid body on soil and in the bucket, bucket-soil resistance,
cylinder loads, relief valves and tilt, masked reset isolation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rockrl.config import compose
from rockrl.task.scripted import level_bucket_angle, track_tip, wrap_angle
from rockrl.sim.contact import ContactMaterial, normal_load_rate
from rockrl.sim.excavator import Excavator
from rockrl.sim.materials import SoilMaterial
from rockrl.sim.world import BucketShape, MeshHit, World, cylinder_load_rate, sphere_vs_bucket

G = 9.81


@pytest.fixture(scope="module")
def cfg():
    return compose(["sim=ci"])


@pytest.fixture(scope="module")
def world(cfg):
    return World(cfg, device="cpu", num_envs=1)


def _rock_state(w: World, env: int = 0):
    return w.rock_pos.numpy()[env].astype(float), w.rock_vel.numpy()[env].astype(float)


def _free_fall(world, g):
    world.drop_height = 3.0  # far above the soil: no contact during the test
    world.reset_all_default(rock_x=-9.5)
    z0 = _rock_state(world)[0][2]
    steps = 6
    for _ in range(steps):
        world.step()
    pos, vel = _rock_state(world)
    n = steps * world.substeps * world.contact.rock_substeps  # the rock's own steps (multirate rock)
    dt = world.rock_dt
    # semi-implicit Euler: v_n = -g n dt, z_n = z_0 - g dt^2 n (n + 1) / 2
    assert vel[2] == pytest.approx(-g * n * dt, rel=1e-4)
    assert pos[2] == pytest.approx(z0 - g * dt * dt * n * (n + 1) / 2, abs=2e-4)
    assert abs(pos[0] + 9.5) < 1e-5 and abs(pos[1]) < 1e-5
    assert np.linalg.norm(world.rock_omega.numpy()[0]) < 1e-6
    world.drop_height = 0.5


def test_rock_free_fall_matches_symplectic_euler(world):
    _free_fall(world, G)


def test_sim_gravity_is_the_one_gravity_of_soil_rock_and_machine():
    """sim.gravity = 3.71 (Mars): the rock falls at it, the soil's force kernel and the machine's links use it
    (machine.gravity reads sim.gravity), and the beds made under it are cached under their own name."""
    from rockrl.sim.bed import BedBank

    cfg = compose(["sim=ci", "sim.gravity=3.71"])
    assert cfg.machine.gravity == 3.71
    w = World(cfg, device="cpu", num_envs=1)
    assert tuple(w.soil.gravity) == pytest.approx((0.0, 0.0, -3.71))
    assert w.machine.gravity == pytest.approx(3.71)
    _free_fall(w, 3.71)
    standard = compose(["sim=ci"]).sim
    assert BedBank.cache_key(w.material, cfg.sim, [0]) != BedBank.cache_key(w.material, standard, [0])


def test_rock_comes_to_rest_on_the_soil(world):
    world.reset_all_default(rock_x=-9.5)
    track = []
    for _ in range(300):  # 5 s: a 0.5 m drop, the landing, rocking on the grains, rest
        world.step()
        track.append(_rock_state(world))
    pos = np.array([p for p, _ in track])
    speed = np.array([np.linalg.norm(v) for _, v in track])
    assert speed[-30:].mean() < 0.05, f"rock still moving: {speed[-30:].mean():.3f} m/s"
    assert np.linalg.norm(pos[-1] - pos[-60]) < 0.02, "rock creeps"
    # resting on top of the bed: CoM above the surface minus a shallow embedment, never through the bed
    half = float(world.rocks.half_height[0])
    assert pos[-1][2] - half > world.surface_z - 0.25
    assert pos[:, 2].min() - half > world.z_floor
    assert world.health.numpy()[0] & World.FATAL_FLAGS == 0


def _bucket_q_for(exc: Excavator, q_arm_boom, alpha_target):
    """Bucket cylinder q giving frame-B angle alpha_target, boom/arm fixed (bisection on the wrapped error)."""
    lo, hi = exc.p.stroke_min[2], exc.p.stroke_max[2]
    qs = np.linspace(lo, hi, 400)
    err = [abs(wrap_angle(exc.bucket_pose(np.array([*q_arm_boom, qb]))[1] - alpha_target)) for qb in qs]
    return np.array([*q_arm_boom, qs[int(np.argmin(err))]]), float(np.min(err))


def _rock_in_tilted_bucket(substeps: int, rock_substeps: int = 1):
    """A rock dropped into the bucket held still in the air, mouth tilted 15 deg toward the cutting edge, 2 s:
    (rock position in the bucket frame per control step, final rock speed, the world)."""
    w = World(compose(["sim=ci", f"sim.substeps={substeps}", f"sim.contact.rock_substeps={rock_substeps}"]),
              device="cpu", num_envs=1)
    exc = Excavator(w.machine)
    alpha_level = level_bucket_angle(w.machine.tip_radius)
    assert abs(alpha_level + 0.34) < 0.05  # mouth normal (0.333, 0.943) in frame B
    alpha = alpha_level + math.radians(15.0)  # mouth tilted 15 deg toward the cutting edge (dumping side)
    # the arm curled in far enough that the bucket cylinder can reach that angle
    q, err = min((_bucket_q_for(exc, (0.3, qa), alpha) for qa in np.linspace(exc.p.stroke_min[1], exc.p.stroke_max[1], 18)), key=lambda r: r[1])
    assert err < 0.01
    w.reset_all_default(rock_x=-9.5)
    w.q.assign(q[None].astype(np.float32))
    w.q_speed_cmd.zero_()
    w.step()  # pose the bucket
    pin, alpha_actual = exc.bucket_pose(q)
    # the pin in the world: the base-frame pin carried by the machine body's static pitch and heave for this
    # pose (relative to the reference pose; a few mm here)
    pitch, heave = float(w.pitch_roll.numpy()[0][0]), float(w.base_heave.numpy()[0])
    assert abs(pitch) < 2e-3 and abs(heave) < 5e-3
    pivot = np.array([0.0, 0.0, w.surface_z])
    pin_world = pivot + _rotate_y(pin - pivot, pitch) + np.array([0.0, 0.0, heave])
    np.testing.assert_allclose(w.bucket_xform.numpy()[0][:3], pin_world, atol=1e-4)
    centre = pin + _rotate_y(w.bucket.cavity_centre, alpha_actual)
    assert centre[2] > w.surface_z + 1.5, "bucket must be clear of the soil for this test"
    start = centre + np.array([0.0, 0.0, 0.25])
    w.rock_pos.assign(start[None].astype(np.float32))
    w.rock_vel.zero_()
    w.rock_omega.zero_()
    w.q_speed_cmd.zero_()
    rel = []
    for _ in range(240):  # 1 s to land and settle, then 1 s watched
        w.step()
        p = w.rock_pos.numpy()[0].astype(float)
        rel.append(_rotate_y(p - pin, -alpha_actual))
    return np.array(rel), float(np.linalg.norm(w.rock_vel.numpy()[0])), w


def _assert_rock_at_rest_in_bucket(rel, speed):
    assert np.linalg.norm(rel[-1] - rel[-60]) < 0.01, f"rock slides in the bucket: {rel[-60]} -> {rel[-1]}"
    assert np.linalg.norm(rel[-1] - rel[-120]) < 0.02
    assert speed < 0.03
    assert rel[-1][2] > -1.5  # still in the bucket, not fallen out


def _assert_bucket_carries_the_rock_weight(w):
    """The control step's mean contact wrench on the still bucket is the resting rock's weight (base frame ~ world
    here; it counted one substep too many before, +1/n)."""
    weight = float(w.rock_mass.numpy()[0]) * 9.81
    f = w.bucket_wrench_mean.numpy()[0][:3]  # N: the rock pushes the bucket down
    assert abs(f[2] + weight) < 0.01 * weight and np.hypot(f[0], f[1]) < 0.01 * weight, (f, weight)


@pytest.mark.parametrize("value", [0, 1.5, "two"])
def test_bad_rock_substeps_is_a_config_error_naming_the_key(value):
    from rockrl.util.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.contact.rock_substeps"):
        World(compose(["sim=ci", f"sim.contact.rock_substeps={value}"]), device="cpu", num_envs=1)


@pytest.mark.parametrize("key,value", [("rock_ground_friction", "rough"), ("rock_restitution", -0.1),
                                       ("rock_stiffness", True)])
def test_bad_contact_coefficient_is_a_config_error_naming_the_key(key, value):
    from rockrl.config import complete
    from rockrl.sim.world import ContactSettings
    from rockrl.util.errors import ConfigError

    contact = lambda val: complete({"contact": {key: val}}, "sim").contact  # noqa: E731  (the shipped rest)
    with pytest.raises(ConfigError, match=f"sim.contact.{key}"):
        ContactSettings.from_cfg(contact(value))
    assert ContactSettings.from_cfg(contact(1)).__dict__[key] == 1.0  # an integer is a number


def test_the_soils_friction_on_the_bucket_and_the_rock_is_the_materials(world):
    """material.interface reaches the soil-bucket and soil-rock contacts (a value of the scenario's material: the
    world reads cfg.material); the rock-steel one stays sim.contact's. The bed bank is the default's (no part of it)."""
    from rockrl.sim.bed import BedBank

    assert float(world.soil_bucket.friction) == pytest.approx(world.material.steel_friction)
    assert float(world.soil_rock.friction) == pytest.approx(world.material.rock_friction)
    cfg = compose(["sim=ci", "material.interface.steel_friction=0.3", "material.interface.rock_friction=0.7"])
    w = World(cfg, device="cpu", num_envs=1)
    assert float(w.soil_bucket.friction) == pytest.approx(0.3)
    assert float(w.soil_rock.friction) == pytest.approx(0.7)
    assert float(w.rock_bucket.friction) == pytest.approx(float(cfg.sim.contact.rock_steel_friction))
    assert BedBank.cache_key(w.material, cfg.sim, [0]) == BedBank.cache_key(world.material, cfg.sim, [0])


def _default_substeps() -> int:
    """Substeps per control step of the configured default fidelity (dirt, radius 0.08 m, sim.dt_fraction)."""
    default = compose(["sim=default"])
    dirt = SoilMaterial.for_sim(default.material, default.sim)
    return math.ceil(1.0 / float(default.sim.control_hz) / dirt.stable_dt)


def test_rock_rests_in_bucket_tilted_15_degrees():
    # the default fidelity's time step (28 substeps at dt_fraction 0.1: dirt, radius 0.08 m): at sim=ci's coarser
    # 16 the rock creeps in yaw in the bucket. Taken from the configured default, so a change of sim.dt_fraction
    # is checked here too.
    default = compose(["sim=default"])
    rel, speed, w = _rock_in_tilted_bucket(_default_substeps(), int(default.sim.contact.rock_substeps))
    _assert_rock_at_rest_in_bucket(rel, speed)
    _assert_bucket_carries_the_rock_weight(w)


def test_rock_substeps_keep_the_rock_still_at_a_coarse_soil_step_and_load_the_bucket_with_its_weight():
    """Multirate rock (sim.contact.rock_substeps): at half the default's soil substeps, 2 rock substeps give the
    rock the default's own step, so it rests in the tilted bucket as it does there; the bucket's mean load (the
    reaction of each rock substep weighted 1/k) is the rock's weight."""
    coarse = max(1, _default_substeps() // 2)
    rel, speed, w = _rock_in_tilted_bucket(coarse, 2)
    assert w.rock_dt == pytest.approx(w.dt / 2)
    _assert_rock_at_rest_in_bucket(rel, speed)
    _assert_bucket_carries_the_rock_weight(w)


def _rotate_y(v, angle):
    v = np.asarray(v, dtype=float)
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]])


def _drag_force(cfg, depth: float, on_step=None, series: list | None = None) -> float:
    """Mean horizontal soil force on the bucket while dragging its tip 1 m toward the machine at ``depth``;
    ``on_step(world)`` after every control step; ``series`` receives the per-step forces averaged."""
    w = World(cfg, device="cpu", num_envs=1)
    exc = Excavator(w.machine)
    w.reset_all_default(rock_x=-6.0)  # rock out of the way, near the machine
    alpha_dig = math.pi / 2 + 0.35
    z = w.surface_z - depth
    forces = []
    phase_targets = [(np.array([-11.2, z + 0.6]), 110, False), (np.array([-11.2, z]), 60, False),
                     (np.array([-10.2, z]), 130, True)]
    for target, steps, record in phase_targets:
        for _ in range(steps):
            q = w.q.numpy()[0].astype(float)
            a = track_tip(exc, q, target, alpha_dig, w.machine.speed_limits, max_pin_speed=0.5)
            w.q_speed_cmd.assign((a * w.machine.speed_limits)[None].astype(np.float32))
            w.step()
            if on_step is not None:
                on_step(w)
            if record:
                forces.append(w.bucket_wrench_mean.numpy()[0][0])  # x component of the contact force
    if series is not None:
        series.extend(forces[30:])
    return float(np.mean(forces[30:]))


def _standard_error(x) -> float:
    """Standard error of the mean of a correlated series, from 10 block means."""
    x = np.asarray(x, float)
    blocks = x[: len(x) // 10 * 10].reshape(10, -1).mean(axis=1)
    return float(blocks.std(ddof=1) / math.sqrt(10))


@pytest.fixture(scope="module")
def awake_drag():
    """depth -> (mean drag, per-step series) of the awake bed (sim.sleep off, whatever the default), shared by the
    tests below: the sleeping bed is compared with it."""
    out = {}
    awake = compose(["sim=ci", "sim.sleep.enabled=false"])
    for d in (0.05, 0.18, 0.30):
        series = []
        out[d] = (_drag_force(awake, d, series=series), series)
    return out


def test_drag_resistance_grows_with_depth(awake_drag):
    f = [awake_drag[d][0] for d in (0.05, 0.18, 0.30)]
    # dragging toward the machine (+x): the soil pushes the bucket back (-x), harder the deeper the cut
    assert f[0] < 0.0
    assert f[0] > 1.1 * f[1] and f[1] > 1.1 * f[2], f"forces at 0.05/0.18/0.30 m: {f}"
    assert f[2] < 1.3 * f[0]


@pytest.fixture(scope="module")
def asleep_drag():
    """The 0.18 m drag through the sleeping bed (sim.sleep on, as shipped), for the test below:
    (mean drag, per-step series, per control step: the bucket's mean wrench, the soil-body contact history, the
    sleeping share, and per wake zone the touched grains and how far the farthest lies outside the zone (m))."""
    from rockrl.sim.dem import BODY_HIST_BUCKET, BODY_HIST_ROCK

    steps = []

    def record(w):
        soil, r = w.soil, w.soil.radius.numpy()
        touched = w.hist_soil_active.numpy()
        frames, halves = w.wake_frame.numpy(), w.wake_half.numpy()  # (p, q) and half extents, zone 0 bucket, 1 rock
        zones = []
        for zone, bit in ((0, int(BODY_HIST_BUCKET)), (1, int(BODY_HIST_ROCK))):
            idx = np.nonzero(touched & bit)[0]
            if len(idx) == 0:
                zones.append((0, -np.inf))
                continue
            p, q = frames[zone][:3], frames[zone][3:]  # quaternion x, y, z, w
            d = soil.pos.numpy()[idx] - p
            u, qw = -q[:3], q[3]  # rotate d by the inverse rotation
            local = d + 2.0 * np.cross(u, np.cross(u, d) + qw * d)
            zones.append((len(idx), float(np.max(np.abs(local) - halves[zone] - r[idx, None]))))
        steps.append((w.bucket_wrench_mean.numpy().copy(), touched.copy(), float(soil.sleeping_share()[0]), zones))

    series = []
    cfg = compose(["sim=ci", "sim.sleep.enabled=true"])
    return _drag_force(cfg, 0.18, on_step=record, series=series), series, steps


def test_sleeping_grains_stay_out_of_the_bodies_reach_and_the_drag_is_the_awake_one(awake_drag, asleep_drag):
    """sim.sleep: every grain a body touched in the last substep lies in that body's wake zone (so it was awake,
    and a sleeping one would have been woken), while most of the bed sleeps; the drag resistance at 0.18 m does not
    differ from the awake bed's by more than 3 standard errors (the drag of one cut fluctuates by ~10 %: a 10 %
    bound would test the noise)."""
    asleep, s_asleep, steps = asleep_drag
    for zone in (0, 1):
        outside = max(s[3][zone][1] for s in steps)
        assert outside <= 0.0, (zone, outside)  # m beyond the zone's half extents plus the grain's radius
    touched = sum(n for s in steps for n, _ in s[3])
    share = np.mean([s[2] for s in steps])
    assert touched > 100 and share > 0.3, (touched, share)
    awake, s_awake = awake_drag[0.18]
    se = math.hypot(_standard_error(s_awake), _standard_error(s_asleep))
    assert abs(asleep - awake) < 3.0 * se and se < 0.2 * abs(awake), (asleep, awake, se)


def test_cylinder_forces_hold_the_arm_out(world):
    world.reset_all_default(rock_x=-9.5)
    world.q_speed_cmd.zero_()
    world.step()
    f = world.cylinder_force_kN.numpy()[0]
    assert 300.0 < f[0] < 1500.0  # boom cylinders push: hundreds of kN holding the arm out
    assert abs(f[1]) > 50.0


def test_bucket_pushed_into_ground_is_force_limited_and_tilts(cfg):
    w = World(cfg, device="cpu", num_envs=1)
    exc = Excavator(w.machine)
    w.reset_all_default(rock_x=-6.0)
    down = np.array([[-1.0, -1.0, 0.0]], np.float32) * w.machine.speed_limits.astype(np.float32)
    pitch, tip_z, force = [], [], []
    for _ in range(240):
        w.q_speed_cmd.assign(down)
        w.step()
        pitch.append(float(w.pitch_roll.numpy()[0][0]))
        force.append(w.cylinder_force_kN.numpy()[0].astype(float))
        tip_z.append(exc.forward_kinematics(w.q.numpy()[0].astype(float))["bucket_tip"][1])
    force = np.array(force)
    # cylinder forces never exceed what the relief valves hold
    assert np.all(force <= w.machine.force_limits_kN + 1e-3)
    assert np.all(force >= -w.machine.pull_force_limits_kN - 1e-3)
    # the boom presses down until its cylinders pull at their limit
    assert force[:, 0].min() < -0.9 * w.machine.pull_force_limits_kN[0]
    # pressing the bucket down lifts the front of the machine (pitch > 0) ...
    assert max(pitch) > 0.01
    # ... and the ground stops the bucket: in the machine's own frame the tip goes no deeper than the
    # tilt explains (front lifted by pitch at the tip's reach) plus a few cm of ground compliance
    lift = max(pitch) * 13.5
    assert min(tip_z) > w.z_floor - lift - 0.1


def test_masked_reset_leaves_other_envs_untouched(cfg):
    w = World(cfg, device="cpu", num_envs=3)
    w.q_speed_cmd.assign(np.tile(np.array([[0.1, -0.1, 0.05]], np.float32), (3, 1)))
    for _ in range(5):
        w.step()
    names = ("q", "rock_pos", "rock_vel", "rock_rot", "cylinder_force_kN", "pitch_roll")
    before = {k: getattr(w, k).numpy().copy() for k in names}
    soil_before = w.soil.state_numpy()
    q0 = w.machine.initial_q_for_rock_x(np.full(3, -11.0)).astype(np.float32)
    w.set_reset_inputs(mask=np.array([0, 1, 0], np.int32), geometry=np.array([1, 1, 1], np.int32),
                       density=np.full(3, 2100.0, np.float32), rock_xy=np.tile([-11.0, 0.0], (3, 1)).astype(np.float32),
                       rock_rot=np.tile([0, 0, 0, 1], (3, 1)).astype(np.float32), q0=q0,
                       bed_index=np.zeros(3, np.int32))
    w.reset()
    after = {k: getattr(w, k).numpy() for k in names}
    soil_after = w.soil.state_numpy()
    for k in names:
        np.testing.assert_array_equal(after[k][[0, 2]], before[k][[0, 2]], err_msg=k)
        assert not np.array_equal(after[k][1], before[k][1]) or k in ("rock_vel", "rock_rot", "pitch_roll"), k
    for k in ("pos", "vel", "omega"):
        np.testing.assert_array_equal(soil_after[k][[0, 2]], soil_before[k][[0, 2]], err_msg=k)
    np.testing.assert_array_equal(soil_after["pos"][1], w.bed_bank.pos[0])


@pytest.mark.parametrize("plates", ["world", "thick"])
def test_clearance_grid_bounds_the_distance_to_the_plates_and_gives_the_mesh_querys_hits(world, plates):
    """The bucket's clearance grid (the broad phase of sphere_vs_bucket): each cell's value is a lower bound of the
    distance from any point in it to the plates' surface, it rejects most centres in the bounding sphere that are
    out of reach, and the hits with it are those of the bare mesh query (a grid that never rejects, always signed),
    to the bit. ``thick``: plates of 12-16 cm, whose cells deep inside the steel are farther from its surface than
    their half diagonal (the world's 4-8 cm plates have none): the grid must not call those outside."""
    import trimesh
    import warp as wp

    from rockrl.sim.geometry import make_bucket_mesh
    from rockrl.sim.world import make_bucket_shape

    bucket = world.bucket if plates == "world" else make_bucket_mesh(plate_thickness=0.12, lip_thickness=0.16)
    mesh = wp.Mesh(points=wp.array(bucket.vertices.astype(np.float32), dtype=wp.vec3),
                   indices=wp.array(bucket.faces.astype(np.int32).ravel(), dtype=wp.int32))
    shape = make_bucket_shape(mesh, bucket, "cpu")
    bare = BucketShape()
    bare.mesh, bare.half_thickness = shape.mesh, shape.half_thickness
    bare.bound_centre, bare.bound_radius = shape.bound_centre, shape.bound_radius
    bare.clearance = wp.full((1, 1, 1), -1.0, dtype=float)  # never rejects: every centre in the sphere is queried
    bare.grid_origin, bare.inv_cell = shape.grid_origin, shape.inv_cell

    @wp.kernel
    def probe(s: BucketShape, b: BucketShape, pts: wp.array(dtype=wp.vec3), radius: float,
              dist: wp.array(dtype=float), bound: wp.array(dtype=float), hits: wp.array(dtype=MeshHit),
              bare_hits: wp.array(dtype=MeshHit)):
        i = wp.tid()
        p = pts[i]
        q = wp.mesh_query_point_no_sign(s.mesh, p, 1.0e6)
        dist[i] = wp.length(p - wp.mesh_eval_position(s.mesh, q.face, q.u, q.v))
        g = (p - s.grid_origin) * s.inv_cell
        bound[i] = s.clearance[int(wp.floor(g[0])), int(wp.floor(g[1])), int(wp.floor(g[2]))]
        hits[i] = sphere_vs_bucket(s, wp.transform_identity(), p, radius, s.half_thickness)
        bare_hits[i] = sphere_vs_bucket(b, wp.transform_identity(), p, radius, b.half_thickness)

    rng = np.random.default_rng(0)
    centre, r_b = np.asarray(shape.bound_centre, dtype=float), shape.bound_radius
    d = rng.normal(size=(40000, 3))
    pts = centre + d / np.linalg.norm(d, axis=1, keepdims=True) * r_b * rng.uniform(0, 1, (len(d), 1)) ** (1 / 3)
    # and centres about the plates, from inside the steel (the middle of the thickest plate) to beyond reach: grains
    # in contact, deep ones included
    surface = trimesh.Trimesh(bucket.vertices, bucket.faces)
    on, face = trimesh.sample.sample_surface(surface, 20000, seed=0)
    half = 0.5 * max(bucket.plate_thickness, bucket.lip_thickness)
    depth = rng.uniform(-half, 0.1, len(on))
    pts = np.concatenate([pts, on + surface.face_normals[face] * depth[:, None]])
    n, radius = len(pts), 0.08  # a default soil grain
    out = [wp.zeros(n, dtype=float), wp.zeros(n, dtype=float), wp.zeros(n, dtype=MeshHit), wp.zeros(n, dtype=MeshHit)]
    wp.launch(probe, n, inputs=[shape, bare, wp.array(pts.astype(np.float32), dtype=wp.vec3), radius], outputs=out)
    dist, bound, hits, bare_hits = (a.numpy() for a in out)
    assert np.all(bound <= dist), (bound - dist).max()
    reach = radius + shape.half_thickness
    out_of_reach = dist > reach + 0.1
    assert (bound[out_of_reach] > reach).mean() > 0.9  # the grid spares them the mesh query
    hit = hits["hit"] == 1
    assert hit.sum() > 5000  # enough centres within reach of a plate
    # the contacts of a grain resting on a plate (overlap < 1 cm) take the query without the sign, their cell being
    # outside the steel; the centres inside a plate (pushed out, overlap beyond the reach) the signed one
    shallow = hit & (hits["overlap"] < 0.01)
    assert shallow.sum() > 1000 and ((bound > 0) & shallow).sum() > 0.95 * shallow.sum()
    assert (hits["overlap"][hit] > reach).sum() > 500
    for k in ("hit", "normal", "overlap", "point"):
        assert np.array_equal(hits[k][hits["hit"] == 1], bare_hits[k][hits["hit"] == 1]), k
    assert np.array_equal(hits["hit"], bare_hits["hit"])


def test_relief_valves_hold_the_per_substep_load_of_a_bucket_driven_into_the_ground(cfg):
    """Boom and arm at full speed down into the bed for 4 s: in no substep may a cylinder's load (probe_max, the load
    each substep's relief valves read) go far past its relief setting, and pressed into the ground the bucket holds
    about that setting, not a limit cycle. The relief valves as a stall switch (a cylinder moved at full speed while
    the last substep's load was below relief) reached 2.95 x here, 138 of the 240 control steps above 1.3 x; solved
    with the load's response to the normal force alone (no friction in it), 1.56 x (the boom cycling 0.4 <-> 1.4 x)."""
    from rockrl.sim.world import PROBE_KEYS
    w = World(cfg, device="cpu", num_envs=1)
    w.enable_probes()
    w.reset_all_default(rock_x=-6.0)
    k = PROBE_KEYS.index("cylinder_load_ratio")
    down = np.array([[-1.0, -1.0, 0.0]], np.float32) * w.machine.speed_limits.astype(np.float32)
    worst = []
    for _ in range(240):
        w.q_speed_cmd.assign(down)
        w.reset_probes()
        w.step()
        worst.append(float(w.probe_max.numpy()[0, k]))
    worst = np.array(worst)
    assert worst.max() < 1.15, worst.max()
    assert (worst > 1.1).sum() <= 1, np.round(worst, 2)
    pressed = worst[60:]  # the bucket on the ground from ~0.5 s on: held at the relief setting
    assert np.median(pressed) > 0.8 and pressed.min() > 0.6, np.round(pressed, 2)


def test_relief_valves_solved_with_the_cross_response_meet_the_load_another_cylinder_presses_on():
    """The arm pushes the bucket into the ground at its relief setting while the boom lowers and the bucket curls at
    full speed (sim=ci, 140 control steps): the bucket's motion loads the arm through the contacts within a substep.
    Each valve solved with its own response alone (sim.contact.relief_cross_sweeps 0, the default) meets that load a
    substep late: single substeps at 11.9 x relief (the 10M-step bang-bang soak's 96 x is this kind of substep,
    BENCHMARKS.md). With 3 sweeps of the cross response the worst substep is 3 x (what is left: contacts that appear
    within a substep, the linearisation); the load at the end of every control step stays at the setting either way."""
    from rockrl.sim.world import PROBE_KEYS

    k = PROBE_KEYS.index("cylinder_load_ratio")
    worst = {}
    for sweeps in (0, 3):
        w = World(compose(["sim=ci", f"sim.contact.relief_cross_sweeps={sweeps}"]), device="cpu", num_envs=1)
        w.enable_probes()
        w.reset_all_default(rock_x=-7.0)
        cmd = np.array([[-1.0, 1.0, 1.0]], np.float32) * w.machine.speed_limits.astype(np.float32)
        push, pull = w.machine.force_limits_kN, w.machine.pull_force_limits_kN
        substep, step_end = [], []
        for _ in range(140):
            w.q_speed_cmd.assign(cmd)
            w.reset_probes()
            w.step()
            substep.append(float(w.probe_max.numpy()[0, k]))
            f = w.cylinder_force_kN.numpy()[0]
            step_end.append(float(np.where(f > 0, f / push, -f / pull).max()))
        worst[sweeps] = max(substep)
        assert max(step_end) < 1.1, (sweeps, max(step_end))
    assert worst[0] > 8.0 and worst[3] < 0.4 * worst[0] and worst[3] < 4.0, worst


@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_bad_relief_cross_sweeps_is_a_config_error_naming_the_key(value):
    from rockrl.util.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.contact.relief_cross_sweeps"):
        World(compose(["sim=ci", f"sim.contact.relief_cross_sweeps={value}"]), device="cpu", num_envs=1)


def test_the_load_response_the_relief_valves_solve_with_is_the_contacts_normal_springs_and_dashpots(world):
    """The relief valves' load response (rockrl.sim.excavator, "Relief valves"): a contact's normal law gives
    (k_n dt, c_n = 2 zeta sqrt(k_n m)), nothing out of contact and no spring beyond the crush limit; the bucket's twist
    per unit speed of each cylinder (bucket_kinematics) is the host Jacobian's column in the tilted machine; a contact
    point's share per cylinder is its rate times (n . u_i) (d . u_i), u_i that twist's velocity at the point and d the
    contact's force per unit normal force (n + mu t sliding)."""
    import warp as wp

    @wp.kernel
    def probe(mat: ContactMaterial, twist: wp.array(dtype=wp.spatial_vector), pin: wp.vec3, point: wp.vec3,
              normal: wp.vec3, direction: wp.vec3, overlaps: wp.array(dtype=float), m: float, dt: float,
              rates: wp.array(dtype=wp.vec2), shares: wp.array(dtype=wp.spatial_vector)):
        i = wp.tid()
        rates[i] = normal_load_rate(mat, overlaps[i], m, dt)
        shares[i] = cylinder_load_rate(twist, 0, pin, point, normal, direction, rates[i])

    w = world
    w.reset_all_default(rock_x=-9.5)
    w.q_speed_cmd.assign(np.array([[0.2, -0.3, 0.1]], np.float32))
    for _ in range(3):
        w.step()
    q = w.q.numpy()[0].astype(float)
    jac = Excavator(w.machine).jacobian(q)
    pr = w.pitch_roll.numpy()[0].astype(float)
    c, s = math.cos, math.sin
    r_pitch = np.array([[c(pr[0]), 0, s(pr[0])], [0, 1, 0], [-s(pr[0]), 0, c(pr[0])]])
    r_roll = np.array([[1, 0, 0], [0, c(pr[1]), -s(pr[1])], [0, s(pr[1]), c(pr[1])]])
    rot = r_roll @ r_pitch
    twist = w.cylinder_twist.numpy().reshape(3, 6)
    for i in range(3):
        np.testing.assert_allclose(twist[i, :3], rot @ np.array([0.0, jac[2, i], 0.0]), atol=1e-5)
        np.testing.assert_allclose(twist[i, 3:], rot @ np.array([jac[0, i], 0.0, jac[1, i]]), atol=1e-5)
    mat = w.soil_bucket
    m, dt = 5.0, w.dt
    crush = float(mat.crush_overlap)
    overlaps = np.array([-0.01, 0.0, 0.5 * crush, 1.5 * crush], np.float32)
    pin = w.bucket_xform.numpy()[0][:3].astype(float)
    point, normal = pin + np.array([-1.5, 0.3, -0.8]), np.array([0.6, 0.0, 0.8])
    direction = normal + 0.5 * np.array([0.8, 0.0, -0.6])  # sliding at mu = 0.5 along the plate
    rates, shares = wp.zeros(4, dtype=wp.vec2), wp.zeros(4, dtype=wp.spatial_vector)
    wp.launch(probe, 4, inputs=[mat, w.cylinder_twist, wp.vec3(*pin), wp.vec3(*point), wp.vec3(*normal),
                                wp.vec3(*direction), wp.array(overlaps, dtype=float), m, dt, rates, shares])
    rates, shares = rates.numpy(), shares.numpy()
    c_n = 2.0 * float(mat.damping_ratio) * math.sqrt(float(mat.k_normal) * m)
    np.testing.assert_allclose(rates, [[0, 0], [0, 0], [float(mat.k_normal) * dt, c_n], [0, c_n]], rtol=1e-5)
    u = [twist[i, 3:] + np.cross(twist[i, :3], point - pin) for i in range(3)]
    g = np.array([np.dot(normal, ui) * np.dot(direction, ui) for ui in u])
    np.testing.assert_allclose(shares[2], np.concatenate([rates[2, 0] * g, rates[2, 1] * g]), rtol=1e-4)
