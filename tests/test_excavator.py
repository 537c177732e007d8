"""CAT 365-class excavator: kinematics, start table, reach, actuation limits, statics, base tilt.

Hand calculations use the YAML numbers directly (link laid horizontal toward the work area: a local point
[along, height] sits at pivot + (-along, +height) in base (x, z)), not the module's own code paths.
"""


import numpy as np
import pytest
import warp as wp
from omegaconf import OmegaConf

from rockrl.config import compose
from rockrl.util.errors import ConfigError
from rockrl.sim import excavator as exc
from rockrl.sim.warp_utils import init_warp

from devices import DEVICES  # the coupled relief solve also runs on the GPU

SURFACE_Z = -1.30
G = 9.81


@pytest.fixture(scope="module")
def cfg():
    return OmegaConf.to_container(compose([]).machine, resolve=True)  # conf/machine/cat365.yaml, gravity from sim


@pytest.fixture(scope="module")
def params(cfg):
    init_warp()
    return exc.ExcavatorParams.from_cfg(cfg)


@pytest.fixture(scope="module")
def machine(params):
    return exc.Excavator(params)


def _laid_forward(pivot, along_height):
    return np.asarray(pivot, float) + np.array([-along_height[0], along_height[1]])


def _circle_intersections(c1, r1, c2, r2):
    d = np.linalg.norm(c2 - c1)
    a = (r1**2 - r2**2 + d**2) / (2 * d)
    h = np.sqrt(r1**2 - a**2)
    e = (c2 - c1) / d
    base = c1 + a * e
    n = np.array([-e[1], e[0]])
    return base + h * n, base - h * n


def test_forward_kinematics_matches_hand_pose_with_links_aligned(cfg, params, machine):
    """Boom chord horizontal, arm and bucket continuing it straight toward the work area: the cylinder lengths
    that produce this pose are computed by hand from the YAML pins, then FK must return the straight chain."""
    g = cfg["geometry"]
    cyl = cfg["cylinders"]
    foot = np.array(g["boom_foot"])
    rod1 = _laid_forward(foot, g["boom"]["cylinder_rod_pin"])
    q1 = np.linalg.norm(rod1 - np.array(g["boom_cylinder_base"])) - cyl["boom"]["reference_length"]
    arm_pin = foot + np.array([-g["boom"]["length"], 0.0])
    arm_cyl_base = _laid_forward(foot, g["boom"]["arm_cylinder_base_pin"])
    rod2 = _laid_forward(arm_pin, g["arm"]["cylinder_rod_pin"])
    q2 = np.linalg.norm(rod2 - arm_cyl_base) - cyl["arm"]["reference_length"]
    bucket_pin = arm_pin + np.array([-g["arm"]["length"], 0.0])
    link_pin = _laid_forward(bucket_pin, g["bucket"]["link_pin"])
    rocker_pivot = _laid_forward(arm_pin, g["arm"]["rocker_pivot"])
    bk_base = _laid_forward(arm_pin, g["arm"]["bucket_cylinder_base_pin"])
    joints = _circle_intersections(rocker_pivot, g["bucket_linkage"]["rocker_length"], link_pin,
                                   g["bucket_linkage"]["link_length"])
    joint = max(joints, key=lambda p: p[1])  # the rocker joint rides above the arm (cylinder on the arm top)
    q3 = np.linalg.norm(joint - bk_base) - cyl["bucket"]["reference_length"]
    k = machine.forward_kinematics(np.array([q1, q2, q3]))
    assert k["valid"]
    np.testing.assert_allclose(k["arm_pin"], arm_pin, atol=1e-9)
    np.testing.assert_allclose(k["bucket_pin"], bucket_pin, atol=1e-9)
    np.testing.assert_allclose(k["rocker_joint"], joint, atol=1e-9)
    tip = bucket_pin + np.array([-g["bucket"]["tip_radius"], 0.0])
    np.testing.assert_allclose(k["bucket_tip"], tip, atol=1e-9)
    for name in ("boom_angle", "arm_angle", "bucket_angle"):  # pointing at the work area = pi about +y
        assert abs(np.cos(k[name]) + 1.0) < 1e-12, name
    # the same pose in Warp (float32), as frame B: tip at (tip_radius, 0, 0) in B
    out = exc.evaluate_warp(params.to_warp(), np.array([[q1, q2, q3]]))
    xf = wp.transform(wp.vec3(*out["pose"][0][:3]), wp.quat(*out["pose"][0][3:]))
    tip_w = wp.transform_point(xf, wp.vec3(params.tip_radius, 0.0, 0.0))
    np.testing.assert_allclose(np.array(tip_w)[[0, 2]], tip, atol=2e-5)
    # and z_B (the mouth) then faces down, the shell side (-z_B) up
    np.testing.assert_allclose(np.array(wp.transform_vector(xf, wp.vec3(0.0, 0.0, 1.0))), [0, 0, -1], atol=1e-5)  # float32 pose from float32 q


def test_closures_hold_and_jacobian_matches_finite_differences(params, machine):
    rng = np.random.default_rng(1)
    h = 1e-6
    for q in np.r_[rng.uniform(params.stroke_min, params.stroke_max, (20, 3)),
                  np.c_[np.zeros((9, 2)), np.linspace(params.stroke_min[2], params.stroke_max[2], 9)]]:
        k = machine.forward_kinematics(q)
        assert k["valid"]
        L = params.reference_length + q
        np.testing.assert_allclose(np.linalg.norm(k["boom_cylinder_rod"] - k["boom_cylinder_base"]), L[0], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(k["arm_cylinder_rod"] - k["arm_cylinder_base"]), L[1], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(k["rocker_joint"] - k["bucket_cylinder_base"]), L[2], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(k["rocker_joint"] - k["rocker_pivot"]), params.rocker_length,
                                   atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(k["bucket_link_pin"] - k["rocker_joint"]), params.link_length,
                                   atol=1e-9)
        fd = np.zeros((3, 3))
        for i in range(3):
            dq = np.zeros(3)
            dq[i] = h
            (pp, ap), (pm, am) = machine.bucket_pose(q + dq), machine.bucket_pose(q - dq)
            fd[:, i] = [(pp[0] - pm[0]) / (2 * h), (pp[2] - pm[2]) / (2 * h),
                        np.angle(np.exp(1j * (ap - am))) / (2 * h)]
        np.testing.assert_allclose(machine.jacobian(q), fd, atol=2e-5)
        # four-bar transmission: link vs bucket crank and cylinder vs rocker stay far from dead points
        unit = lambda v: v / np.linalg.norm(v)  # noqa: E731
        cross = lambda a, b: abs(a[0] * b[1] - a[1] * b[0])  # noqa: E731
        j, kk = k["bucket_link_pin"], k["rocker_joint"]
        assert cross(unit(j - kk), unit(j - k["bucket_pin"])) > 0.40
        assert cross(unit(kk - k["bucket_cylinder_base"]), unit(kk - k["rocker_pivot"])) > 0.40
        # sense of the cylinders: boom extension raises, arm and bucket extension curl in
        k1, k2, k3 = k["dtheta_dq"]
        assert k1 > 0 and k2 < 0 and k3 < 0


def test_warp_matches_numpy_reference(params, machine):
    rng = np.random.default_rng(2)
    n = 32
    q = rng.uniform(params.stroke_min, params.stroke_max, (n, 3))
    qd = rng.uniform(-params.speed_limits, params.speed_limits, (n, 3))
    f = rng.normal(0.0, 1e5, (n, 3))
    m = rng.normal(0.0, 1e5, (n, 3))
    out = exc.evaluate_warp(params.to_warp(), q, qd, f, m)
    assert np.all(out["valid"] == 1.0)
    for i in range(n):
        pin, alpha = machine.bucket_pose(q[i])
        np.testing.assert_allclose(out["pose"][i][:3], pin, atol=2e-4)
        quat = np.array([0.0, np.sin(alpha / 2), 0.0, np.cos(alpha / 2)])
        assert min(np.abs(out["pose"][i][3:] - quat).max(), np.abs(out["pose"][i][3:] + quat).max()) < 2e-5
        np.testing.assert_allclose(out["jacobian"][i], machine.jacobian(q[i]), rtol=1e-4, atol=1e-4)
        lin, ang = machine.bucket_velocity(q[i], qd[i])
        np.testing.assert_allclose(out["twist"][i], np.concatenate([ang, lin]), atol=1e-4)
        ref = machine.cylinder_forces_kN(q[i], f[i], m[i])
        np.testing.assert_allclose(out["force_kN"][i], ref, rtol=2e-4, atol=0.05)
        np.testing.assert_allclose(out["tilt"][i], machine.base_tilt(q[i], f[i], m[i]), rtol=1e-3, atol=2e-6)
    # the per-env loads kernel the world can launch after the contact substeps gives the same numbers
    vec3 = lambda a: wp.array(np.asarray(a, np.float32), dtype=wp.vec3)  # noqa: E731
    force_kN, tilt = wp.zeros(n, wp.vec3), wp.zeros(n, wp.vec2)
    wp.launch(exc.excavator_loads_step, n, inputs=[params.to_warp(), vec3(q), vec3(f), vec3(m)],
              outputs=[force_kN, tilt])
    np.testing.assert_allclose(force_kN.numpy(), out["force_kN"], rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(tilt.numpy(), out["tilt"], rtol=1e-6, atol=1e-8)


def test_initial_table_rows_clear_the_rock(params, machine):
    """Every appendix-A row at its band's far edge (x_rock = lower edge; x >= -8.0 at -8.0; the open last row,
    which uniform sampling on [-11.5, -8.0] never reaches, at -11.5): strokes inside the limits, the whole tip
    circle above the soil, the tip beyond the rock's far side (0.6 m half size) with 0.3 m to spare and at least
    0.5 m above the soil, the pin above the rock top (CoM up to 1.0 m above the surface + 0.6 m): the bucket starts
    in the air above and beyond the rock and cannot touch it as it falls."""
    edges, rows = params.initial_q_table()
    assert len(rows) == 9 and np.allclose(edges, [-8.0, -8.5, -9.0, -9.5, -10.0, -10.5, -11.0, -11.5])
    far_edges = list(edges) + [edges[-1]]
    rock_half, rock_top = 0.6, SURFACE_Z + 1.0 + 0.6
    for q, x_rock in zip(rows, far_edges):
        assert np.all(q >= params.stroke_min) and np.all(q <= params.stroke_max), q
        k = machine.forward_kinematics(q)
        pin, tip = k["bucket_pin"], k["bucket_tip"]
        assert pin[1] - params.tip_radius > SURFACE_Z, (q, pin)
        assert tip[0] < x_rock - rock_half - 0.3, (q, pin, tip)
        assert pin[1] > rock_top and tip[1] > SURFACE_Z + 0.5, (q, pin, tip)
    # the lookup: row k for edges[k] <= x < edges[k-1]
    xs = np.array([-7.5, -8.0, -8.2, -8.5, -9.99, -11.5, -11.6])
    np.testing.assert_array_equal(params.initial_q_for_rock_x(xs), rows[[0, 0, 1, 1, 4, 7, 8]])


def test_reach_at_ground_and_digging_depth(machine):
    reach = machine.reach_at_ground()
    assert abs(reach - 13.0) < 0.7, reach
    depth = machine.max_digging_depth()
    assert 8.0 < depth < 9.7, depth


def _control_step(params, q, cmd, force_kN, dt, spring_rate_kN=None, damper_rate_kN=None, prev_speed=None,
                  cross_spring_kN=None, cross_damper_kN=None, cross_sweeps=0, device=None):
    n = len(q)
    v3 = lambda a: wp.array(np.asarray(np.zeros((n, 3)) if a is None else a, np.float32).reshape(n, 3),  # noqa: E731
                            dtype=wp.vec3, device=device)
    m33 = lambda a: wp.array(np.asarray(np.zeros((n, 3, 3)) if a is None else a, np.float32).reshape(n, 3, 3),  # noqa: E731
                             dtype=wp.mat33, device=device)
    z = lambda t: wp.zeros(n, t, device=device)  # noqa: E731
    arrays = dict(q=v3(q), speed=z(wp.vec3), p0=z(wp.transform), p1=z(wp.transform), twist=z(wp.spatial_vector))
    wp.launch(exc.excavator_control_step, n, device=device, inputs=[
        params.to_warp(), v3(cmd), v3(force_kN), v3(spring_rate_kN), v3(damper_rate_kN), v3(prev_speed),
        m33(cross_spring_kN), m33(cross_damper_kN), int(cross_sweeps), float(dt)],
        outputs=[arrays["q"], arrays["speed"], arrays["p0"], arrays["p1"], arrays["twist"]])
    return {k: v.numpy() for k, v in arrays.items()}


def test_speed_and_stroke_limits(params, machine):
    dt = 1.0 / 60.0
    lo, hi, vmax = params.stroke_min, params.stroke_max, params.speed_limits
    q = np.array([[0.0, 0.0, 0.0],                      # free: commands above the limits get clamped
                  [0.0, 0.0, 0.0],
                  hi - np.array([0.001, 0.002, 0.001]),  # a step from the end: stops at the end
                  hi.copy(),                              # at the end: pushing further does nothing
                  lo.copy()])                             # at the retracted end: pulling does nothing
    cmd = np.array([[1.0, -1.0, 1.0], [0.1, -0.2, 0.05], vmax, vmax, -vmax])
    out = _control_step(params, q, cmd, np.zeros((5, 3)), dt)
    np.testing.assert_allclose(out["speed"][0], [0.3, -0.3, 0.2], atol=1e-5)
    np.testing.assert_allclose(out["speed"][1], [0.1, -0.2, 0.05], atol=1e-5)
    np.testing.assert_allclose(out["q"][2], hi, atol=1e-6)
    np.testing.assert_allclose(out["speed"][2], [0.06, 0.12, 0.06], atol=1e-3)
    np.testing.assert_allclose(out["speed"][3], 0.0, atol=1e-6)
    np.testing.assert_allclose(out["speed"][4], 0.0, atol=1e-6)
    for i in range(5):
        q_ref, v_ref = machine.actuate(q[i], cmd[i], np.zeros(3), dt)
        np.testing.assert_allclose(out["q"][i], q_ref, atol=1e-5)
        np.testing.assert_allclose(out["speed"][i], v_ref, atol=1e-3)
    # kinematic outputs: poses at start/end and the start twist match the reference
    pin0, _ = machine.bucket_pose(q[1])
    pin1, _ = machine.bucket_pose(out["q"][1])
    np.testing.assert_allclose(out["p0"][1][:3], pin0, atol=2e-4)
    np.testing.assert_allclose(out["p1"][1][:3], pin1, atol=2e-4)
    lin, ang = machine.bucket_velocity(q[1], out["speed"][1])
    np.testing.assert_allclose(out["twist"][1], np.concatenate([ang, lin]), atol=1e-4)
    # the twist integrates to the pose change over the step (first order)
    np.testing.assert_allclose((pin1 - pin0) / dt, lin, rtol=0.02, atol=1e-3)


def _relief_lines(params):
    """(cracking push, cracking pull, G push, G pull): the valve characteristic v = v_cmd - G (F - F_c) of the
    module docstring, from the YAML numbers (35 MPa at full flow, 10 % override)."""
    o = 0.10
    push, pull = params.force_limits_kN, params.pull_force_limits_kN
    c_push, c_pull = push / (1 + o), pull / (1 + o)
    return c_push, c_pull, params.speed_limits / (push - c_push), params.speed_limits / (pull - c_pull)


@pytest.mark.parametrize("device", DEVICES)
def test_relief_valves_solved_with_the_other_cylinders_motion(params, machine, device):
    """sim.contact.relief_cross_sweeps: a cylinder held at its relief setting while another one moves at full speed
    into a stiff contact that loads both. Solved with its own response alone, its valve does not see the load the other
    one's motion adds within the step (it stays stalled, and the load after the step is far past relief); with the
    cross response its speed puts that load on the valve's line. The Warp solve agrees with the numpy reference, and
    with zero cross terms any number of sweeps is the solve without them, bitwise."""
    c_push, c_pull, g_push, g_pull = _relief_lines(params)
    vmax = params.speed_limits
    dt = 1.0 / 60.0 / 28.0
    cmd = np.array([[0.0, vmax[1], vmax[2]]] * 3)  # the arm pushes at full command, the bucket curls at full speed
    force = np.array([[0.0, params.force_limits_kN[1], 0.1 * c_push[2]]] * 3)  # the arm at its setting (stalled)
    prev = np.zeros((3, 3))
    own = np.array([0.0, 30.0 * params.force_limits_kN[1] / vmax[1], 0.0])  # the arm's contact: S v_max = 30 x relief
    cross = np.zeros((3, 3, 3))
    cross[1:, 1, 2] = 0.5 * own[1]  # the arm's load per unit bucket speed (a dashpot: no spring part)
    out = {n: _control_step(params, np.zeros((3, 3)), cmd, force, dt, None, own[None].repeat(3, 0), prev,
                            None, cross, n, device=device) for n in (0, 3)}
    v0, v3 = out[0]["speed"], out[3]["speed"]
    # without the cross response the arm ignores the bucket: the same as the solve without it
    np.testing.assert_array_equal(out[0]["q"][0], _control_step(params, np.zeros((1, 3)), cmd[:1], force[:1], dt, None,
                                                                own[None], prev[:1], device=device)["q"][0])
    load_after = lambda v: force[1, 1] + own[1] * (v[1] - prev[1, 1]) + cross[1, 1, 2] * (v[2] - prev[1, 2])  # noqa: E731
    assert load_after(v0[1]) > 5.0 * params.force_limits_kN[1]  # the bucket's motion: far past relief
    f3 = load_after(v3[1])
    np.testing.assert_allclose(v3[1, 1], cmd[1, 1] - g_push[1] * (f3 - c_push[1]), atol=1e-4)  # on the arm valve's line
    # driven back, the load on the line between the setting (stalled) and ~1.09 x it (at the speed limit backwards)
    assert params.force_limits_kN[1] < f3 < 1.1 * params.force_limits_kN[1] and v3[1, 1] < 0.0
    np.testing.assert_allclose(v3[1, 2], vmax[2], atol=1e-5)  # the bucket meets nothing of its own: full speed
    q_ref, v_ref = machine.actuate(np.zeros(3), cmd[1], force[1], dt, None, own, prev[1], None, cross[1], 3)
    np.testing.assert_allclose(v3[1], v_ref, atol=1e-4)
    np.testing.assert_allclose(out[3]["q"][1], q_ref, atol=1e-6)
    # zero cross terms: 1 or 3 sweeps are the solve without them, bitwise
    plain = _control_step(params, np.zeros((3, 3)), cmd, force, dt, None, own[None].repeat(3, 0), prev,
                          device=device)
    for n in (1, 3):
        same = _control_step(params, np.zeros((3, 3)), cmd, force, dt, None, own[None].repeat(3, 0), prev, None,
                             None, n, device=device)
        np.testing.assert_array_equal(same["q"], plain["q"])


def test_relief_valve_characteristic_without_a_load_response(params, machine):
    """S_i = 0: the valve's linear pressure-flow line, each cylinder on its own. Full command against the setting
    (35 MPa x area) stalls; at cracking the commanded speed; halfway through the override band half the speed; an
    overload drives the cylinder back (at its speed limit at most); a load that helps the motion (pushed while
    retracting) moves it on, faster once its port relief opens; a pull load mirrors it on the annulus."""
    push, pull = params.force_limits_kN, params.pull_force_limits_kN
    c_push, c_pull, g_push, g_pull = _relief_lines(params)
    vmax = params.speed_limits
    assert params.relief_override == pytest.approx(0.10)
    np.testing.assert_allclose(c_push * 1.1, push, rtol=1e-12)
    q = np.zeros((8, 3))
    cmd = np.array([vmax, vmax, vmax, vmax, -vmax, -vmax, 0.5 * vmax, -vmax])
    force = np.array([push,                       # at the setting: stalled
                      c_push,                     # at cracking: the commanded speed
                      0.5 * (c_push + push),      # half the override band: half the speed
                      3.0 * push,                 # far beyond: driven back at the speed limit
                      0.9 * c_push,               # retracting, a push load below cracking: commanded
                      push * 1.05,                # retracting with the load beyond cracking: faster, capped
                      push,                       # half command against the setting: driven back a little
                      -pull])                     # pulling against the annulus setting: stalled
    out = _control_step(params, q, cmd, force, 1.0 / 60.0)
    expect = np.array([np.zeros(3), vmax, 0.5 * vmax, -vmax, -vmax, -vmax, 0.5 * vmax - g_push * (push - c_push),
                       np.zeros(3)])
    np.testing.assert_allclose(out["speed"], expect, atol=2e-5)
    for i in range(len(q)):
        q_ref, v_ref = machine.actuate(q[i], cmd[i], force[i], 1.0 / 60.0)
        np.testing.assert_allclose(v_ref, expect[i], atol=1e-9)
        np.testing.assert_allclose(out["q"][i], q_ref, atol=1e-6)
    # capacities: 35 MPa on the class bores (2 x 190 mm boom, 215 mm arm, 190 mm bucket)
    np.testing.assert_allclose(push, 35e6 * np.pi / 4 * np.array([2 * 0.19**2, 0.215**2, 0.19**2]) / 1e3, rtol=1e-9)


def test_relief_valve_solved_with_the_load_response_and_per_cylinder(params, machine):
    """With the load's response S_i (kN s/m) to the cylinder's own speed the speed is the implicit solution
    v = v_cmd - G (F_prev + S_i (v - v_prev) - F_c): its load F(v) then lies on the valve line. A load below cracking
    whose prediction stays below is the flow source, to the bit; a predicted overload of one cylinder leaves the other
    two at their commanded speeds (a relief valve sees its own chamber only)."""
    c_push, c_pull, g_push, g_pull = _relief_lines(params)
    vmax = params.speed_limits
    dt = 1.0 / 60.0 / 28.0
    rate = 30.0 * params.force_limits_kN / vmax  # a stiff contact: S v_max = 30 x the setting
    cmd = np.array([[0.3, -0.2, 0.15], [0.3, 0.3, 0.2], [0.3, 0.3, 0.2]])
    force = np.array([0.5 * c_push,                          # far below: flow source
                      [0.99 * c_push[0], 10.0, -20.0],        # boom at 99 % of cracking, accelerating from rest
                      [5.0 * c_push[0], 10.0, -20.0]])        # boom grossly overloaded, the others free
    rates = np.array([rate, [rate[0], 0.0, 0.0], [rate[0], 0.0, 0.0]])
    prev = np.array([cmd[0], np.zeros(3), np.zeros(3)])
    out = _control_step(params, np.zeros((3, 3)), cmd, force, dt, None, rates, prev)  # a pure dashpot
    v = out["speed"]
    clamp = np.clip(cmd.astype(np.float32), -vmax.astype(np.float32), vmax.astype(np.float32))
    assert np.array_equal(out["q"][0], (np.zeros(3, np.float32) + clamp[0] * np.float32(dt)))  # flow source, bitwise
    np.testing.assert_allclose(v[0], cmd[0], atol=1e-4)
    for row in (1, 2):
        np.testing.assert_allclose(v[row, 1:], cmd[row, 1:], atol=1e-4)  # arm, bucket: not slowed by the boom
        f_v = force[row, 0] + rates[row, 0] * (v[row, 0] - prev[row, 0])  # the boom's load at the solved speed
        on_line = cmd[row, 0] - g_push[0] * (f_v - c_push[0])
        np.testing.assert_allclose(v[row, 0], on_line, atol=1e-4)  # on the valve's line, within the speed limits
    assert 0.0 < v[1, 0] < 0.05 * cmd[1, 0]  # would meet 30 x the setting at full speed: barely starts
    f_1 = force[1, 0] + rates[1, 0] * v[1, 0]
    assert c_push[0] < f_1 < params.force_limits_kN[0]  # at about the setting
    # the gross overload: driven back, just fast enough that the stiff contact lets go to the valve's line (beyond
    # the setting: the valve passes the pump's flow and the rod's), not at the speed limit
    assert -0.5 * vmax[0] < v[2, 0] < 0.0
    for i in range(3):
        q_ref, v_ref = machine.actuate(np.zeros(3), cmd[i], force[i], dt, None, rates[i], prev[i])
        np.testing.assert_allclose(v[i], v_ref, atol=1e-4)


@pytest.mark.parametrize("misjudged", [1.0, 0.6, 1.8])
def test_cylinder_pressed_against_a_rigid_wall_holds_its_relief_force(params, machine, misjudged):
    """Every cylinder at full command against a spring-dashpot wall touched at rest (load F = K x + C v, x the rod's
    travel into it, S v_max = 40 x the setting, mostly dashpot as the soil's and the bed bottom's contacts are),
    substep by substep: the load climbs onto the valve line and stays at the setting (stalled at full command, within
    the override band), without the limit cycle of an explicit valve, also when the S the contacts report is off by
    ``misjudged`` (the true one 0.6-1.8 x it: a residual shrinks by |1 - S_true/S| per substep)."""
    push, pull = params.force_limits_kN, params.pull_force_limits_kN
    vmax, dt = params.speed_limits, 1.0 / 60.0 / 28.0
    s_true = 40.0 * push / vmax
    damper = 0.9 * s_true
    spring = (s_true - damper) / dt
    for sign, limit in ((1.0, push), (-1.0, pull)):
        x, v, f, loads = np.zeros(3), np.zeros(3), np.zeros(3), []
        for _ in range(2000):  # 71 ms
            x, v = machine.actuate(x, sign * vmax, f, dt, spring * dt / misjudged, damper / misjudged, v)
            f = spring * x + damper * v
            loads.append(sign * f / limit)
        loads = np.array(loads)
        # never beyond the setting where the response is known or over-estimated (the grains recede); under-estimated
        # 1.8 x, the first step overshoots 1.8 x and the residual then shrinks by 0.8 per substep
        assert loads.max() < max(misjudged, 1.0) + 1e-6, loads.max()
        np.testing.assert_allclose(loads[-500:], 1.0, atol=1e-3)  # held at the setting, no cycle
    # the old explicit valve (S unknown: 0) at the same wall limit-cycles far beyond the setting
    x, v, f, worst = np.zeros(3), np.zeros(3), np.zeros(3), 0.0
    for _ in range(2000):
        x, v = machine.actuate(x, vmax, f, dt)
        f = spring * x + damper * v
        worst = max(worst, float((f / push).max()))
    assert worst > 5.0


def _line_distance(p, a, b):
    d = (b - a) / np.linalg.norm(b - a)
    r = p - a
    return abs(r[0] * d[1] - r[1] * d[0])


def test_static_cylinder_forces_for_a_payload_at_the_pin(params, machine):
    """5 t hanging at the bucket pin: the extra cylinder forces equal the payload moment about each joint divided
    by that cylinder's lever arm (perpendicular distance of its line of action from the joint); the bucket
    cylinder sees nothing (the load passes through its joint)."""
    payload = 5000.0 * G
    q = params.table_q[4]
    k = machine.forward_kinematics(q)
    base = machine.cylinder_forces_kN(q, np.zeros(3), np.zeros(3))
    loaded = machine.cylinder_forces_kN(q, np.array([0.0, 0.0, -payload]), np.zeros(3))
    extra = loaded - base
    pin = k["bucket_pin"]
    # boom: payload moment about the boom foot (pin ahead of it -> pulls the boom down -> cylinder pushes)
    d1 = _line_distance(k["boom_foot"], k["boom_cylinder_base"], k["boom_cylinder_rod"])
    np.testing.assert_allclose(extra[0], payload * (k["boom_foot"][0] - pin[0]) / d1 / 1e3, rtol=1e-9)
    # arm: payload moment about the arm pin; it curls the arm (tip ahead of and below A) -> cylinder pulls
    d2 = _line_distance(k["arm_pin"], k["arm_cylinder_base"], k["arm_cylinder_rod"])
    np.testing.assert_allclose(abs(extra[1]), payload * abs(k["arm_pin"][0] - pin[0]) / d2 / 1e3, rtol=1e-9)
    assert extra[1] < 0
    assert abs(extra[2]) < 1e-9
    # the same by virtual work on the pin height: F_i = m g dz_pin/dq_i
    np.testing.assert_allclose(extra, payload * machine.jacobian(q)[1] / 1e3, rtol=1e-9, atol=1e-9)
    # class magnitudes: the boom cylinders carry hundreds of kN holding the front out, within capacity
    assert 300.0 < base[0] < params.force_limits_kN[0], base
    assert 50.0 < abs(base[1]) < params.pull_force_limits_kN[1], base


def test_bucket_moment_maps_through_the_four_bar(params, machine):
    """A pure moment on the bucket: the bucket cylinder force equals -M dalpha/dq3 (virtual work), and the same
    moment is reacted by every joint behind it."""
    q = params.table_q[2]
    k = machine.forward_kinematics(q)
    base = machine.cylinder_forces_kN(q, np.zeros(3), np.zeros(3))
    m = 50e3
    extra = machine.cylinder_forces_kN(q, np.zeros(3), np.array([0.0, m, 0.0])) - base
    np.testing.assert_allclose(extra, -m * k["dtheta_dq"] / 1e3, rtol=1e-12)


def _k_pitch_and_roll(p):
    """Analytic stiffness of the spring layout: per spring k = k_s * (L/n) * (w/2); sum of x^2 over a midpoint
    grid = n (L/n)^2 (n^2 - 1)/12, four rows; rows at y = +-g/2 +- w/4."""
    n, L, w, gauge = p.springs_along, p.track_length, p.shoe_width, p.track_gauge
    k = p.subgrade_modulus * (L / n) * (w / 2)
    k_pitch = 4 * k * (L / n) ** 2 * n * (n**2 - 1) / 12
    k_roll = 4 * n * k * ((gauge / 2) ** 2 + (w / 4) ** 2)
    return k_pitch, k_roll


def test_tilt_zero_at_rest_and_rising_with_a_bucket_pushed_into_the_ground(params, machine):
    model = params.to_warp()
    q0 = params.reference_q
    # rest: ground-bearing pressure in the class range, zero tilt (numpy and Warp)
    area = 2 * params.track_length * params.shoe_width
    assert 80e3 < params.operating_weight * G / area < 100e3
    np.testing.assert_allclose(machine.base_tilt(q0, np.zeros(3), np.zeros(3)), 0.0, atol=1e-12)
    out = exc.evaluate_warp(model, q0[None])
    np.testing.assert_allclose(out["tilt"][0], 0.0, atol=1e-6)
    # the ground pushes up on the bucket (bucket pressed down): the front (-x) rises, pitch > 0, linear in the
    # load while every spring stays in contact, matching the analytic pitch stiffness
    k_pitch, _ = _k_pitch_and_roll(params)
    x_pin = machine.forward_kinematics(q0)["bucket_pin"][0]
    forces = np.array([5e3, 10e3, 20e3, 40e3])
    pitch = np.array([machine.base_tilt(q0, [0.0, 0.0, f], np.zeros(3))[0] for f in forces])
    assert np.all(np.diff(pitch) > 0) and pitch[0] > 0
    np.testing.assert_allclose(pitch, -x_pin * forces / k_pitch, rtol=1e-6)
    assert np.degrees(pitch[-1]) < 0.5  # a fraction of a degree for a 40 kN push at ~11 m
    out = exc.evaluate_warp(model, np.repeat(q0[None], 4, 0), bucket_force=np.c_[0 * forces, 0 * forces, forces])
    np.testing.assert_allclose(out["tilt"][:, 0], pitch, rtol=2e-3)


def test_liftoff_then_tipping_when_pushed_past_the_limit(params, machine):
    q0 = params.reference_q
    k_pitch, _ = _k_pitch_and_roll(params)
    x_pin = machine.forward_kinematics(q0)["bucket_pin"][0]
    x, y, k = machine.track_springs()
    # 100 kN up at the bucket: the centre of pressure leaves the kern (L/6), the front springs lift off, the
    # pitch exceeds the all-in-contact (linear) prediction, and the springs still balance the load
    f_up = 100e3
    loads = machine.support_loads(q0, [0.0, 0.0, f_up], np.zeros(3))
    pitch, roll, tipped, heave = machine.support_tilt_raw(*loads)
    assert not tipped
    comp = -heave + x * pitch - y * roll
    forces = k * np.maximum(comp, 0.0)
    assert np.any(comp < 0) and np.all(comp[x > 0] > 0)  # the front (-x) lifted, the rear carries
    np.testing.assert_allclose([forces.sum(), (x * forces).sum(), -(y * forces).sum()],
                               [-loads[0], loads[1], loads[2]], rtol=1e-6, atol=1e-3 * abs(loads[0]))
    rel = machine.base_tilt(q0, [0.0, 0.0, f_up], np.zeros(3))[0]
    assert rel > 1.2 * (-x_pin * f_up / k_pitch)
    # past the rear track edge the machine tips: pitch saturates at the limit (numpy and Warp)
    f_tip = 200e3
    assert machine.base_tilt(q0, [0.0, 0.0, f_tip], np.zeros(3))[0] == pytest.approx(params.tilt_limit)
    out = exc.evaluate_warp(params.to_warp(), np.stack([q0, q0]), bucket_force=[[0, 0, f_up], [0, 0, f_tip]])
    assert out["tilt"][0, 0] == pytest.approx(rel, rel=2e-3)
    assert out["tilt"][1, 0] == pytest.approx(params.tilt_limit, rel=1e-6)


def test_off_centre_load_rolls_the_machine(params, machine):
    q0 = params.reference_q
    _, k_roll = _k_pitch_and_roll(params)
    z_pin = machine.forward_kinematics(q0)["bucket_pin"][1]
    # 20 kN down acting 0.8 m toward +y of the pin (a rock off-centre in the bucket): +y side goes down
    f = np.array([0.0, 0.0, -20e3])
    mom = np.cross([0.0, 0.8, 0.0], f)
    roll = machine.base_tilt(q0, f, mom)[1]
    np.testing.assert_allclose(roll, -0.8 * 20e3 / k_roll, rtol=1e-6)
    # a lateral force on the bucket (+y) at pin height rolls it toward +y, proportional to the height above ground
    roll_lat = machine.base_tilt(q0, [0.0, 10e3, 0.0], np.zeros(3))[1]
    np.testing.assert_allclose(roll_lat, -(z_pin - params.ground_z) * 10e3 / k_roll, rtol=1e-6)
    assert machine.base_tilt(q0, np.zeros(3), np.zeros(3))[1] == 0.0
    out = exc.evaluate_warp(params.to_warp(), np.stack([q0, q0]), bucket_force=[f, [0, 10e3, 0]],
                            bucket_moment=[mom, [0, 0, 0]])
    np.testing.assert_allclose(out["tilt"][:, 1], [roll, roll_lat], rtol=2e-3)


def test_config_errors_name_the_key(cfg):
    import copy

    bad = copy.deepcopy(cfg)
    bad["speed_limits"] = [0.3, -0.3, 0.2]
    with pytest.raises(ConfigError, match="machine.speed_limits"):
        exc.ExcavatorParams.from_cfg(bad)
    bad = copy.deepcopy(cfg)
    bad["initial_configuration"]["q"][3] = [0.03, -0.15, -2.0]
    with pytest.raises(ConfigError, match=r"machine.initial_configuration.q\[3\]"):
        exc.ExcavatorParams.from_cfg(bad)
    bad = copy.deepcopy(cfg)
    bad["geometry"]["bucket_linkage"]["link_length"] = 3.0
    with pytest.raises(ConfigError, match="machine.geometry"):
        exc.ExcavatorParams.from_cfg(bad)
    bad = copy.deepcopy(cfg)
    del bad["masses"]["arm"]
    with pytest.raises(ConfigError, match="machine.masses.arm"):
        exc.ExcavatorParams.from_cfg(bad)


def _run_base_dynamics(params, q, force, moment, u0, u_dot0, dt, steps):
    """(u (n, 3), u_dot (n, 3), pitch history (n, steps)) of the Warp body dynamics under constant loads."""
    n = len(q)
    v3 = lambda a: wp.array(np.asarray(a, np.float32).reshape(n, 3), dtype=wp.vec3)  # noqa: E731
    u, ud = v3(u0), v3(u_dot0)
    hist = wp.zeros((n, steps), dtype=float)
    wp.launch(exc.base_dynamics_run, n, inputs=[params.to_warp(), v3(q), v3(force), v3(moment), dt, steps, u, ud, hist])
    return u.numpy(), ud.numpy(), hist.numpy()


def test_body_dynamics_settle_to_the_static_equilibrium(params, machine):
    """From the unloaded rest state, a constant bucket load (a push up at the bucket that lifts the front
    springs off; a lateral push that rolls it) settles, through the damped spring dynamics, to the
    quasi-static equilibrium of the Newton solver: heave, pitch and roll within 1e-5 (m, rad)."""
    q0 = params.reference_q
    rest = machine.support_tilt_raw(*machine.support_loads(q0, np.zeros(3), np.zeros(3)))
    u0 = np.array([rest[3], rest[0], rest[1]])
    loads = [([0.0, 0.0, 100e3], [0.0, 0.0, 0.0]), ([0.0, 30e3, 20e3], [0.0, 0.0, 0.0])]
    f = np.array([l[0] for l in loads])
    m = np.array([l[1] for l in loads])
    u, ud, _ = _run_base_dynamics(params, np.stack([q0, q0]), f, m, np.stack([u0, u0]), np.zeros((2, 3)), 1e-3, 4000)
    for i in range(2):
        pitch, roll, tipped, heave = machine.support_tilt_raw(*machine.support_loads(q0, f[i], m[i]))
        assert not tipped
        np.testing.assert_allclose(u[i], [heave, pitch, roll], atol=1e-5)
        assert np.abs(ud[i]).max() < 1e-4
    assert u[0][1] - u0[1] > 1e-3  # the load did move it


def test_body_pitch_oscillates_at_the_spring_frequency(params, machine):
    """Undamped small pitch oscillation about the rest state: angular frequency sqrt(k_pitch / I_pitch) within
    1 %, amplitude rate/omega (all springs in contact; heave and pitch decouple on the symmetric footprint)."""
    import dataclasses

    p = dataclasses.replace(params, base_damping_ratio=1e-9)
    q0 = p.reference_q
    rest = machine.support_tilt_raw(*machine.support_loads(q0, np.zeros(3), np.zeros(3)))
    u0 = np.array([[rest[3], rest[0], rest[1]]])
    dt, steps = 2e-4, 5000
    _, _, hist = _run_base_dynamics(p, q0[None], np.zeros((1, 3)), np.zeros((1, 3)), u0, [[0.0, 1e-3, 0.0]], dt, steps)
    x = hist[0].astype(np.float64) - rest[0]
    up = np.where((x[:-1] < 0) & (x[1:] >= 0))[0]  # upward zero crossings
    t = (up + (-x[up] / (x[up + 1] - x[up]))) * dt
    omega = 2 * np.pi / np.mean(np.diff(t))
    k_pitch, _ = _k_pitch_and_roll(p)
    assert omega == pytest.approx(np.sqrt(k_pitch / p.base_inertia[0]), rel=0.01)
    # amplitude = initial rate / omega, neither growing nor decaying (undamped, symplectic)
    amp_first, amp_last = np.abs(x[: steps // 4]).max(), np.abs(x[-steps // 4:]).max()
    assert amp_first == pytest.approx(1e-3 / omega, rel=0.02) and amp_last == pytest.approx(amp_first, rel=0.02)


def test_goal_region_reachable_with_a_level_bucket(params, machine):
    """The paper's goal (x, z) ~ (-7.0, 1.5) on a 0.3 m disc, reached within 0.2 m: the bucket's cavity centre
    (where a carried rock sits) must get to x >= -6.5 at z = 1.5 +- 0.15 with the mouth within 0.45 rad of level
    (a rock stays in). The first linkage fit stopped at -8.1 m (arm cylinder too short to fold the arm in)."""
    from rockrl.sim.geometry import make_bucket_mesh
    from rockrl.task.scripted import level_bucket_angle

    c = make_bucket_mesh(**params.bucket_mesh_kwargs()).cavity_centre
    level = level_bucket_angle(params.tip_radius)
    grids = [np.linspace(params.stroke_min[i], params.stroke_max[i], 21) for i in range(3)]
    k = machine.forward_kinematics_batch(np.stack(np.meshgrid(*grids), -1).reshape(-1, 3))  # rows: forward_kinematics
    a = k["bucket_angle"]
    centre = k["bucket_pin"] + exc._rot_batch(a, np.array([c[0], c[2]]))  # frame B (x_B, z_B) -> base (x, z)
    ok = k["valid"] & (np.abs((a - level + np.pi) % (2 * np.pi) - np.pi) <= 0.45) & (np.abs(centre[:, 1] - 1.5) < 0.15)
    best = centre[ok, 0].max() if ok.any() else -np.inf
    assert best > -6.5, best
