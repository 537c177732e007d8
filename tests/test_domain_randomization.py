"""Domain randomisation of the contact parameters (rockrl.task.randomization, randomization.contact): per-env
multipliers of soil-soil friction/cohesion (rockrl.sim.dem) and rock-soil/rock-steel friction (rockrl.sim.world)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rockrl.config import compose
from rockrl.task.env import make_env
from rockrl.util.errors import ConfigError
from rockrl.task.randomization import CONTACT_SCALE_NAMES, ContactRandomization, sample_contact_scales
from rockrl.task.scripted import level_bucket_angle, wrap_angle
from rockrl.sim.contact import make_contact_material
from rockrl.sim.dem import SoilDEM
from rockrl.sim.excavator import Excavator
from rockrl.sim.materials import SoilMaterial, load_material_cfg
from rockrl.sim.world import World

G = 9.81
R = 0.1  # m
BOX = dict(x_min=-5.0, x_max=5.0, y_half_width=5.0, depth=5.0, surface_z=0.0)  # bottom at z = -5
DT = 2e-4  # s


def _dirt():
    return SoilMaterial.for_sim(load_material_cfg("dirt"), {"particle": {"radius": R, "polydispersity": 0.0}})


def _block_on_sphere(scales_friction, shoulder_angle, mu=0.5, cohesion_scales=None, soil_soil=None, wall_gap=0.0):
    """Per env: a sphere L resting in the corner of the bed bottom and the x_max wall, and a "block" U (rotation
    locked, like L) on L's shoulder, its contact normal ``shoulder_angle`` from the vertical toward -x: U is on
    an incline of that angle; it sticks for tan(angle) <= mu_env and slides down L's side otherwise (L is pushed
    into the wall and the floor, so it stays). Gravity is vertical; soil-soil material: mu, no cohesion/rolling."""
    mat = _dirt()
    n_env = len(scales_friction)
    # sleep off: a grain at rest sleeps while its dashpot still rings (|v| < sim.sleep.speed), short of the static
    # overlap these tests read
    dem = SoilDEM(n_env, 2, mat, BOX, {"sleep": {"enabled": False}}, dt=DT)
    dem.soil_soil = soil_soil or make_contact_material(mat.k_normal, 0.3, 2 / 7, mu)
    m = mat.mass_of(R)
    k = mat.k_normal
    lower = np.array([BOX["x_max"] - R - wall_gap, 0.0, -5.0 + R - 2.0 * m * G / k])
    normal = np.array([-math.sin(shoulder_angle), 0.0, math.cos(shoulder_angle)])
    upper = lower + (2.0 * R - m * G * math.cos(shoulder_angle) / k) * normal  # at the static overlap
    dem.set_state(np.tile(np.stack([lower, upper]), (n_env, 1)))
    dem.inv_inertia.zero_()
    dem.friction_scale.assign(np.asarray(scales_friction, np.float32))
    if cohesion_scales is not None:
        dem.cohesion_scale.assign(np.asarray(cohesion_scales, np.float32))
    return dem, m


def _contact_force_on_upper(dem, m):
    """Contact force on each env's U (N) from one substep, and the U-L normal: m dv/dt - m g (semi-implicit
    Euler: dv = F/m dt exactly), U touches only L."""
    pos = dem.pos.numpy().reshape(-1, 2, 3).astype(np.float64)
    v0 = dem.vel.numpy().reshape(-1, 2, 3).astype(np.float64)
    dem.substep()
    v1 = dem.vel.numpy().reshape(-1, 2, 3).astype(np.float64)
    m_u = 1.0 / dem.inv_mass.numpy().reshape(-1, 2)[:, 1].astype(np.float64)
    f = m_u[:, None] * ((v1[:, 1] - v0[:, 1]) / dem.dt - np.array([0.0, 0.0, -G]))
    d = pos[:, 1] - pos[:, 0]
    return f, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("scales", [(0.95, 1.05), (1.05, 0.95)])
def test_block_sticks_or_slides_by_its_own_envs_friction(scales):
    """Incline at atan(0.5); env friction 0.5 x 0.95 slides, 0.5 x 1.05 sticks (threshold atan(mu * scale))."""
    mu = 0.5
    dem, m = _block_on_sphere(scales, math.atan(mu), mu)
    x_start = dem.pos.numpy().reshape(-1, 2, 3)[:, 1].copy()
    dem.simulate(int(0.2 / DT))
    x_mid = dem.pos.numpy().reshape(-1, 2, 3)[:, 1].copy()
    f, n = _contact_force_on_upper(dem, m)
    dem.simulate(int(0.1 / DT))
    x_end = dem.pos.numpy().reshape(-1, 2, 3)[:, 1]
    f_n = np.einsum("ij,ij->i", f, n)
    f_t = np.linalg.norm(f - f_n[:, None] * n, axis=1)
    for e, s in enumerate(scales):
        if s < 1.0:  # mu * s < tan(angle) = mu: slides: the tangential force sits on the Coulomb cone of this env
            assert np.linalg.norm(x_end[e] - x_start[e]) > 2e-3
            assert f_t[e] / f_n[e] == pytest.approx(mu * s, rel=1e-3)
        else:  # sticks: static friction carries m g sin, no creep
            assert np.linalg.norm(x_end[e] - x_mid[e]) < 1e-6
            # the static force ratio is tan of the resting angle (+0.3 deg of slip while the spring loads), < mu s
            assert f_t[e] / f_n[e] == pytest.approx(mu, rel=0.03) and f_t[e] / f_n[e] < mu * s
            assert np.linalg.norm(f[e]) == pytest.approx(m * G, rel=1e-3)


def test_cohesion_scale_sets_each_envs_static_overlap():
    """U straight on top of L with the dirt's cohesive soil-soil contact: at rest k delta = m g + s F_coh."""
    mat = _dirt()
    scales = (0.5, 1.5)
    dem, m = _block_on_sphere((1.0, 1.0), 0.0, cohesion_scales=scales, soil_soil=mat.soil_soil, wall_gap=0.05)
    dem.simulate(int(0.3 / DT))
    p = dem.pos.numpy().reshape(-1, 2, 3).astype(np.float64)
    overlap = 2.0 * R - np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
    for e, s in enumerate(scales):
        assert overlap[e] == pytest.approx((m * G + s * mat.cohesion_force) / mat.k_normal, rel=0.01)
    # at rest up to float32 position resolution (5e-7 m at |z| = 5 m > v dt: a ulp-sized limit cycle remains)
    assert np.abs(dem.vel.numpy()).max() < 5e-3



@pytest.mark.parametrize("scales", [(0.6, 1.4), (1.4, 0.6)])
def test_rolling_scale_sets_each_envs_rolling_resistance(scales):
    """A sphere U on the shoulder of a sphere L whose rotation is locked, contact normal atan(0.04) from the vertical,
    Coulomb mu 1 (no sliding): U is held by rolling resistance alone where gravity's torque about its centre,
    m g R sin(theta) (the tangential contact force times R), is within the type-C cap mu_r r_eff m g cos(theta),
    r_eff = R / 2: tan(theta) <= mu_r scale / 2 = 0.05 scale. Scale 1.4 (0.07) holds, 0.6 (0.03) rolls off."""
    mu_r = 0.1
    mat = _dirt()
    soil_soil = make_contact_material(mat.k_normal, 0.3, 2 / 7, 1.0, rolling_friction=mu_r)
    dem, _ = _block_on_sphere((1.0, 1.0), math.atan(0.04), soil_soil=soil_soil)
    inv_inertia = np.full(2 * len(scales), 1.0 / (0.4 * mat.mass_of(R) * R * R), np.float32)
    inv_inertia[0::2] = 0.0  # L's rotation locked (held by the floor and the wall), U free to roll
    dem.inv_inertia.assign(inv_inertia)
    dem.rolling_scale.assign(np.asarray(scales, np.float32))
    x_start = dem.pos.numpy().reshape(-1, 2, 3)[:, 1].copy()
    moved = []
    for _ in range(5):  # 0.5 s
        dem.simulate(int(0.1 / DT))
        moved.append(np.linalg.norm(dem.pos.numpy().reshape(-1, 2, 3)[:, 1] - x_start, axis=1))
    moved = np.array(moved)
    for e, s in enumerate(scales):
        if mu_r * s / 2 < 0.04:  # rolls off L's shoulder, faster and faster (35 mm by 0.5 s)
            assert moved[-1, e] > 0.02 and np.all(np.diff(moved[:, e]) > 0)
        else:  # held: it rocks on the rolling spring (< 1 mm) and stays
            assert moved[:, e].max() < 2e-3

def test_soil_envs_are_isolated_bitwise():
    """Env 1 of a 2-env run (env 0 at another friction) is bitwise the same as env 1 run alone."""
    pair, _ = _block_on_sphere((0.9, 0.97), math.atan(0.5))
    alone, _ = _block_on_sphere((0.97,), math.atan(0.5))
    pair.simulate(600)
    alone.simulate(600)
    np.testing.assert_array_equal(pair.pos.numpy()[2:], alone.pos.numpy())
    np.testing.assert_array_equal(pair.vel.numpy()[2:], alone.vel.numpy())
    assert not np.array_equal(pair.pos.numpy()[:2], alone.pos.numpy())


# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world():
    return World(compose(["sim=ci"]), device="cpu", num_envs=2)


def _set_scales(w: World, rows):
    w.reset_contact_scale.assign(np.asarray(rows, np.float32))


def _rot_y(v, angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]])


def test_rock_steel_friction_keeps_the_rock_in_a_steep_bucket_per_env(world):
    """Bucket mouth tilted 60 deg toward the cutting edge: the rock of the env with rock-steel mu x 0.1 slides
    out past the tip, the one with x 1.6 (mu 0.8 > the slope it rests on) stays; identical otherwise."""
    w = world
    exc = Excavator(w.machine)
    alpha = level_bucket_angle(w.machine.tip_radius) + math.radians(60.0)
    best = None
    for qa in np.linspace(-0.9, 0.8, 9):  # an arm position where the bucket cylinder reaches that angle
        for qb in np.linspace(exc.p.stroke_min[2], exc.p.stroke_max[2], 200):
            q = np.array([0.3, qa, qb])
            err = abs(wrap_angle(exc.bucket_pose(q)[1] - alpha))
            if best is None or err < best[0]:
                best = (err, q)
    err, q = best
    assert err < 0.01
    _set_scales(w, [[1, 1, 1, 0.1], [1, 1, 1, 1.6]])
    w.reset_all_default(rock_x=-9.5)
    w.q.assign(np.tile(q[None], (2, 1)).astype(np.float32))
    w.q_speed_cmd.zero_()
    w.step()
    pin, alpha_actual = exc.bucket_pose(q)
    start = pin + _rot_y(w.bucket.cavity_centre, alpha_actual) + np.array([0.0, 0.0, 0.25])
    w.rock_pos.assign(np.tile(start[None], (2, 1)).astype(np.float32))
    w.rock_vel.zero_()
    w.rock_omega.zero_()
    for _ in range(150):
        w.step()
    along = [_rot_y(p - pin, -alpha_actual)[0] for p in w.rock_pos.numpy().astype(float)]  # frame B x: toward tip
    assert along[0] > w.machine.tip_radius + 0.5, f"slippery rock still in the bucket: {along}"
    assert along[1] < w.machine.tip_radius - 0.2, f"rough rock slid out: {along}"


def test_rock_soil_friction_stops_a_spinning_rock_per_env(world):
    """A rock resting on the soil is spun about z: yaw is resisted by the contact friction (normal forces give
    little yaw torque), so the env with rock-soil mu x 0.1 turns much farther than the one with x 1.5."""
    w = world
    _set_scales(w, [[1, 1, 0.1, 1], [1, 1, 1.5, 1]])
    w.reset_all_default(rock_x=-9.5)
    np.testing.assert_array_equal(w.contact_scales()[:, 2], np.float32([0.1, 1.5]))
    for _ in range(150):  # drop and settle
        w.step()
    omega = w.rock_omega.numpy()
    omega[:, 2] += 2.0  # rad/s
    w.rock_omega.assign(omega)

    def yaw():
        x, y, z, q_w = w.rock_rot.numpy().astype(float).T
        return np.arctan2(2 * (q_w * z + x * y), 1 - 2 * (y * y + z * z))

    yaw0 = yaw()
    for _ in range(30):  # 0.5 s
        w.step()
    turned = np.abs((yaw() - yaw0 + np.pi) % (2.0 * np.pi) - np.pi)
    assert turned[0] > 2.5 * turned[1], f"yaw turned {turned}"
    assert w.health.numpy().max() & World.FATAL_FLAGS == 0


def test_world_envs_are_isolated_and_unit_scales_change_nothing(world):
    """Env 1 at scale 1 evolves bitwise the same whether env 0 is randomised or not; env 0 differs."""
    def run(row0):
        _set_scales(world, [row0, [1, 1, 1, 1]])
        world.reset_all_default(rock_x=-9.5)
        world.q_speed_cmd.assign(np.tile(np.float32([[0.1, -0.1, 0.05]]), (2, 1)))
        for _ in range(40):
            world.step()
        return world.soil.pos.numpy().copy(), world.rock_pos.numpy().copy()

    soil_a, rock_a = run([0.5, 0.5, 0.2, 0.2])
    soil_b, rock_b = run([1, 1, 1, 1])
    P = world.particles_per_env
    np.testing.assert_array_equal(soil_a[P:], soil_b[P:])
    np.testing.assert_array_equal(rock_a[1], rock_b[1])
    assert not np.array_equal(soil_a[:P], soil_b[:P])
    np.testing.assert_array_equal(soil_b[:P], soil_b[P:])  # same bed, same scales: the two envs agree


# --------------------------------------------------------------------------------------------------
def test_sampled_scales_follow_the_configured_ranges():
    p = ContactRandomization.from_cfg(compose(["randomization=material",
                                               "randomization.contact.soil_cohesion=[0.5,1.5]"]).randomization.contact)
    assert p.enabled and len(p.ranges) == len(CONTACT_SCALE_NAMES)
    s = sample_contact_scales(40000, p, torch.Generator().manual_seed(0), "cpu")
    for k, (lo, hi) in enumerate(p.ranges):
        col = s[:, k]
        assert col.min() >= lo and col.max() <= hi
        assert col.mean().item() == pytest.approx(0.5 * (lo + hi), abs=0.01 * (hi - lo) + 1e-6)
        assert col.std().item() == pytest.approx((hi - lo) / math.sqrt(12.0), rel=0.02)


def test_env_samples_scales_per_env_on_masked_reset():
    cfg = compose(["sim=ci", "randomization=material"])
    env = make_env(cfg, num_envs=2, device="cpu")
    td = env.reset()
    first = env.world.contact_scales()
    ranges = env.rand.contact.ranges
    for k, (lo, hi) in enumerate(ranges):
        assert np.all(first[:, k] >= lo) and np.all(first[:, k] <= hi)
    assert not np.array_equal(first[0], first[1])
    env.reset(td.set("_reset", torch.tensor([[False], [True]])))
    second = env.world.contact_scales()
    np.testing.assert_array_equal(second[0], first[0])  # env 0 not reset: keeps its material
    assert not np.array_equal(second[1], first[1])


def _trajectory(overrides, steps=20):
    env = make_env(compose(["sim=ci", "seed=3"] + overrides), num_envs=2, device="cpu")
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    obs = [td["observation"].clone()]
    for _ in range(steps):
        td = env.step(td.set("action", 2 * torch.rand(2, 3, generator=gen) - 1))["next"]
        obs.append(td["observation"].clone())
    return torch.stack(obs), env.world.soil.pos.numpy().copy(), env.world.contact_scales()


def test_dr_off_is_bitwise_the_paper_setup():
    """DR off leaves every multiplier at 1; DR on with degenerate [1, 1] ranges gives bitwise the same run (the
    scaled kernels are exact at 1, and the extra draws come after the paper's, so its stream is unchanged)."""
    obs_off, soil_off, scales_off = _trajectory([])
    assert np.all(scales_off == 1.0)
    ones = [f"randomization.contact.{k}=[1.0,1.0]" for k in CONTACT_SCALE_NAMES]
    obs_on, soil_on, scales_on = _trajectory(["randomization=material"] + ones)
    assert np.all(scales_on == 1.0)
    assert torch.equal(obs_off, obs_on)
    np.testing.assert_array_equal(soil_off, soil_on)


def test_bad_ranges_name_the_key():
    with pytest.raises(ConfigError, match="randomization.contact.soil_friction"):
        compose(["randomization=material", "randomization.contact.soil_friction=[-0.2,1.2]"])
    with pytest.raises(ConfigError, match="randomization.contact.rock_steel_friction"):
        compose(["randomization.contact.rock_steel_friction=[1.2,0.8]"])
