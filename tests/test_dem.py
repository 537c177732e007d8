"""SoilDEM engine tests: energy conservation, neighbour search, env isolation, guards, masked restore."""

import math

import numpy as np
import pytest
import warp as wp

from rockrl.sim.bed import BedBank
from rockrl.sim.contact import make_contact_material
from rockrl.sim.dem import (
    HEALTH_NONFINITE,
    HEALTH_OUT_OF_BED,
    HEALTH_RUNAWAY,
    SoilDEM,
)
from rockrl.sim.materials import SoilMaterial, load_material_cfg
from rockrl.sim.warp_utils import cuda_available

from devices import DEVICES  # engine tests that also run on the GPU

R = 0.1
BOX = dict(x_min=-0.5, x_max=0.5, y_half_width=0.5, depth=1.0, surface_z=0.0)  # bottom z = -1


def dirt(radius=R, polydispersity=0.0):
    return SoilMaterial.for_sim(load_material_cfg("dirt"), {"particle": {"radius": radius, "polydispersity": polydispersity}})


def random_spheres(n_envs, n, rng, box=BOX, r=R, z_range=(-0.85, 0.3)):
    """Non-overlapping random centres (rejection sampling) per env, shape (n_envs, n, 3)."""
    out = np.zeros((n_envs, n, 3))
    for e in range(n_envs):
        pts = []
        while len(pts) < n:
            p = np.array([rng.uniform(box["x_min"] + r, box["x_max"] - r),
                          rng.uniform(-box["y_half_width"] + r, box["y_half_width"] - r),
                          rng.uniform(*z_range)])
            if all(np.linalg.norm(p - q) > 2.02 * r for q in pts):
                pts.append(p)
        out[e] = pts
    return out


# --------------------------------------------------------------------------------------------------
def elastic_energy(pos, radius, k, box):
    """Sum of 1/2 k overlap^2 over pairs and over the bottom/side walls (J)."""
    e = 0.0
    n = len(pos)
    for i in range(n):
        for j in range(i + 1, n):
            ov = radius[i] + radius[j] - np.linalg.norm(pos[i] - pos[j])
            if ov > 0:
                e += 0.5 * k * ov * ov
    z_bottom = box["surface_z"] - box["depth"]
    walls = np.stack([pos[:, 2] - z_bottom, pos[:, 0] - box["x_min"], box["x_max"] - pos[:, 0],
                      pos[:, 1] + box["y_half_width"], box["y_half_width"] - pos[:, 1]], axis=1)
    ov = np.maximum(radius[:, None] - walls, 0.0)
    return e + 0.5 * k * float((ov * ov).sum())


def total_energy(dem, k, g=9.81):
    st = dem.state_numpy()
    pos, vel, rad = st["pos"][0].astype(np.float64), st["vel"][0].astype(np.float64), st["radius"][0]
    m = 1.0 / dem.inv_mass.numpy().astype(np.float64)
    kinetic = 0.5 * float((m * (vel**2).sum(axis=1)).sum())
    potential = float((m * g * pos[:, 2]).sum())
    return kinetic + potential + elastic_energy(pos, rad.astype(np.float64), k, BOX)


def test_undamped_frictionless_energy_conservation():
    mat = dirt()
    m_eff = 0.5 * mat.mass_of(R)
    t_c = math.pi * math.sqrt(m_eff / mat.k_normal)
    dem = SoilDEM(1, 12, mat, BOX, dt=t_c / 50)
    elastic = make_contact_material(mat.k_normal, 1.0, 2 / 7, 0.0)  # zeta = 0, mu = 0, no cohesion
    dem.soil_soil = dem.soil_ground = dem.soil_wall = elastic
    rng = np.random.default_rng(3)
    pos = random_spheres(1, 12, rng)
    vel = rng.normal(0.0, 1.5, size=(1, 12, 3))
    dem.set_state(pos, vel)
    e0 = total_energy(dem, mat.k_normal)
    energies, contacts = [], 0
    for _ in range(40):
        dem.simulate(300)
        energies.append(total_energy(dem, mat.k_normal))
        contacts += int(dem.nbr_count.numpy().sum())
    # scale: energy relative to the bottom (kinetic + potential above the floor) ~ several hundred J
    e_scale = e0 - float((1.0 / dem.inv_mass.numpy() * 9.81 * (-1.0 + R)).sum())
    drift = np.abs(np.array(energies) - e0).max() / e_scale
    assert drift < 0.005, drift
    assert dem.health().numpy()[0] == 0  # no skin violation, no overflow: the lists saw every contact
    # the particles did collide a lot: mean speed stays of order 1 m/s and pairs kept meeting
    assert contacts > 0


def test_neighbor_lists_match_brute_force_with_clamped_grid():
    mat = dirt(polydispersity=0.1)
    sim_cfg = {"neighbor": {"skin": 0.5, "max_neighbors": 24, "grid_height": 0.3}}  # particles above: clamped
    rng = np.random.default_rng(0)
    n_envs, n = 3, 40
    pos = random_spheres(n_envs, n, rng, z_range=(-0.89, 0.8))
    rad = R * (1 + rng.uniform(-0.1, 0.1, size=(n_envs, n)))
    dem = SoilDEM(n_envs, n, mat, BOX, sim_cfg)
    dem.set_state(pos, radius=rad)
    assert dem.nz * dem.cell_size < 0.9 + 0.8  # the grid really is clamped below the top particles
    assert_brute_force_lists(dem, range(n_envs))
    assert int(dem.overflow_count.numpy().sum()) == 0


@pytest.mark.parametrize("device", DEVICES)
def test_list_build_finds_pairs_just_inside_the_cut_off_in_every_direction(device):
    """The list build visits only the cells within its reach (rows pruned by their (y, z) distance, x runs cut to
    the chord): pairs 30 um inside the cut-off, the partner of the largest radius (the reach is then tight), along
    axes, face and space diagonals and random directions, from centres near cell edges, above the clamped grid top
    and beyond the bed's walls, are all in each other's lists, and every list is the brute-force one."""
    mat = dirt(polydispersity=0.1)
    sim_cfg = {"neighbor": {"skin": 0.5, "max_neighbors": 24, "grid_height": 0.3}}  # the top cells are clamped
    box = dict(BOX, x_min=-2.0, x_max=2.0, y_half_width=1.5)  # room for 48 pairs without full lists
    dem = SoilDEM(1, 2 * 48, mat, box, sim_cfg, device=device)
    rng = np.random.default_rng(3)
    dirs = [np.array(d, float) for d in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1],
                                         [1, 1, 1], [1, -1, 1], [-1, 1, 1], [1, 1, -1])]
    dirs += [rng.standard_normal(3) for _ in range(48 - len(dirs))]
    u = np.stack([d / np.linalg.norm(d) * rng.choice([-1.0, 1.0]) for d in dirs])
    ra = rng.uniform(mat.min_radius, mat.max_radius, 48)
    ra[16:] = mat.min_radius  # reach short by up to 2 polydispersity r if it took ri for the partner's radius
    rb = np.full(48, mat.max_radius)
    d = (ra + rb + dem.cutoff_extra - 3e-5)[:, None]
    origin, h = np.array(dem.grid_origin), dem.cell_size
    # 16 pairs from anywhere, some beyond the walls and above the grid top (clamped cells); 32 with the partner 1 mm
    # past a grid node, so that a row or an x run cut one cell short loses it
    a = np.stack([rng.uniform(box["x_min"] - 0.15, box["x_max"] + 0.15, 16), rng.uniform(-1.6, 1.6, 16),
                  rng.uniform(-0.95, 0.2, 16)], axis=1)
    b = a + u[:16] * d[:16]
    node = origin + h * np.stack([rng.integers(1, dem.nx, 32), rng.integers(1, dem.ny, 32),
                                  rng.integers(1, dem.nz, 32)], axis=1)
    b = np.concatenate([b, node + 1e-3 * np.sign(u[16:])])
    a = np.concatenate([a, b[16:] - u[16:] * d[16:]])
    dem.set_state(np.concatenate([a, b]), radius=np.concatenate([ra, rb]))
    idx, cnt = dem.nbr_index.numpy(), dem.nbr_count.numpy()
    for k in range(48):
        assert k + 48 in idx[: cnt[k], k] and k in idx[: cnt[k + 48], k + 48], k
    assert_brute_force_lists(dem, [0])
    assert int(dem.overflow_count.numpy().sum()) == 0


def test_radius_above_the_materials_largest_is_an_error():
    """The grid's cells and the list build's reach assume radii up to the material's largest (r (1 + p)): a larger
    one, from set_state or from a bed of the bank, is a clear error, not a silently missed contact."""
    mat = dirt(polydispersity=0.1)
    dem = SoilDEM(1, 2, mat, BOX, {"neighbor": {"skin": 0.5, "max_neighbors": 24}})
    pos = np.array([[[0.0, 0.0, -0.5], [0.3, 0.0, -0.5]]])
    dem.set_state(pos, radius=np.array([R, mat.max_radius]))  # the largest itself is fine
    with pytest.raises(ValueError, match="soil.radius"):
        dem.set_state(pos, radius=np.array([R, 1.2 * R]))
    bank = BedBank(pos, np.zeros_like(pos), np.zeros_like(pos), np.array([[R, 1.2 * R]]))
    with pytest.raises(ValueError, match="bed_bank"):
        dem.restore_envs(wp.array(np.ones(1, np.int32), dtype=wp.int32), bank, wp.zeros(1, dtype=wp.int32))


def assert_brute_force_lists(dem, envs, at="pos"):
    """The lists of ``envs`` hold exactly the pairs of their env within the cut-off (1e-5 m either side of it
    undecided) at the positions ``at`` (the grains' now, or ``pos_at_rebuild``: the references they were built
    from), sorted by index, never the grain itself."""
    n = dem.particles_per_env
    idx, cnt = dem.nbr_index.numpy(), dem.nbr_count.numpy()
    p, r = getattr(dem, at).numpy(), dem.radius.numpy()
    for env in envs:
        for i in range(env * n, (env + 1) * n):
            lst = idx[: cnt[i], i]
            assert np.all(np.diff(lst) > 0)  # sorted, no duplicates
            assert np.all(lst // n == env) and i not in lst  # never another env, never itself
            others = np.arange(env * n, (env + 1) * n)
            others = others[others != i]
            d = np.linalg.norm(p[others] - p[i], axis=1) - r[others] - r[i]
            must = set(others[d < dem.cutoff_extra - 1e-5])
            may = set(others[d < dem.cutoff_extra + 1e-5])
            assert must <= set(lst) <= may, (env, i)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("looped", [False, True])
def test_grid_of_the_due_envs_only_gives_their_brute_force_lists(device, looped):
    """A rebuild of the envs flagged in rebuild_due (the scheduled check, a masked reset) sorts their grains only:
    their lists are the brute-force ones of their new positions, the other envs' lists stay as they were (though
    their grains moved), the cell counts are back to 0 and the flags cleared; then the other envs in turn.
    ``looped``: the rebuild's launches as one block whose threads loop over the grains (sim.blocks_per_sm's
    grid-stride launch; CUDA: on the CPU max_blocks changes nothing)."""
    mat = dirt(polydispersity=0.1)
    rng = np.random.default_rng(3)
    n_envs, n = 8, 40
    dem = SoilDEM(n_envs, n, mat, BOX, {"neighbor": {"skin": 1.0, "max_neighbors": 32}}, device=device)
    if looped:
        dem.sparse_max_blocks = 1  # 256 threads for 320 grains
    dem.set_state(random_spheres(n_envs, n, rng))
    assert_brute_force_lists(dem, range(n_envs))
    for due in ([0, 1, 0, 0, 1, 1, 0, 1], [1, 0, 1, 1, 0, 0, 1, 0]):
        moved = random_spheres(n_envs, n, rng).reshape(-1, 3).astype(np.float32)  # every env's grains elsewhere
        kept_idx, kept_cnt = dem.nbr_index.numpy().copy(), dem.nbr_count.numpy().copy()
        dem.pos.assign(moved)
        dem.rebuild_due.assign(np.array(due, np.int32))
        before = dem.due_rebuilds()
        dem.rebuild_neighbors(only_due=True)
        assert dem.due_rebuilds() == before + sum(due)  # one generation per due env
        assert_brute_force_lists(dem, [e for e in range(n_envs) if due[e]])
        for e in (e for e in range(n_envs) if not due[e]):
            cols = slice(e * n, (e + 1) * n)
            assert np.array_equal(dem.nbr_count.numpy()[cols], kept_cnt[cols])
            assert np.array_equal(dem.nbr_index.numpy()[:, cols], kept_idx[:, cols])
        assert not dem._cell_count.numpy().any() and not dem.rebuild_due.numpy().any()


def frictional_square(sim_cfg):
    """Four touching frictional, cohesive spheres on the floor under slightly tilted gravity."""
    mat = dirt()
    g = 9.81
    dem = SoilDEM(1, 4, mat, BOX, sim_cfg, gravity=(0.2 * g, 0.1 * g, -g))
    z = -1.0 + R
    d = 2 * R - 1e-3
    dem.set_state(np.array([[0, 0, z], [d, 0, z], [0, d, z], [0.5 * d, 0.5 * d, z + 0.8 * d]]))
    return dem


def test_rebuilds_carry_contact_history():
    """A whole rebuild of every list before every substep gives the bitwise trajectory of never rebuilding (history
    is carried by neighbour index)."""
    a, b = frictional_square({}), frictional_square({})
    for _ in range(400):
        a.rebuild_neighbors()
        for dem in (a, b):
            dem.compute_forces()
            dem.integrate()
    assert np.abs(a.nbr_tspring.numpy()).max() > 1e-7  # history is in use
    assert np.array_equal(a.pos.numpy(), b.pos.numpy())
    assert np.array_equal(a.omega.numpy(), b.omega.numpy())
    assert a.health().numpy()[0] == 0


@pytest.mark.parametrize("device", DEVICES)
def test_envs_do_not_influence_each_other(device):
    """Env 1's trajectory is bitwise the same whether env 0 is a dense pile in the same place or empty-ish."""
    mat = dirt()
    rng = np.random.default_rng(1)
    n = 24
    env1 = random_spheres(1, n, rng)[0]
    vel1 = rng.normal(0, 0.5, size=(n, 3))
    full = env1 + np.array([0.03, -0.02, 0.05])  # overlaps env 1's particles in env-local coordinates
    xs = np.linspace(-0.4, 0.4, 6)
    parked = np.array([[x, y, -1.0 + R] for x in xs for y in (-0.4, -0.1, 0.2, 0.4)])[:n]  # resting on the floor
    runs = []
    for env0 in (full, parked):
        dem = SoilDEM(2, n, mat, BOX, device=device)
        dem.set_state(np.stack([env0, env1]), np.stack([np.zeros((n, 3)), vel1]))
        dem.simulate(300)
        runs.append(dem.state_numpy())
    for key in ("pos", "vel", "omega"):
        assert np.array_equal(runs[0][key][1], runs[1][key][1])
    assert not np.array_equal(runs[0]["pos"][0], runs[1]["pos"][0])


def test_health_flags_catch_nan_and_runaway_in_one_env_only():
    mat = dirt()
    rng = np.random.default_rng(2)
    n = 10
    dem = SoilDEM(3, n, mat, BOX)
    dem.set_state(random_spheres(3, n, rng))
    dem.simulate(10)
    assert list(dem.health().numpy()) == [0, 0, 0]
    vel = dem.vel.numpy()
    vel[n + 3] = [np.nan, 0, 0]  # env 1
    vel[2 * n + 5] = [0, 80.0, 0]  # env 2: faster than RUNAWAY_SPEED
    dem.vel.assign(vel)
    assert list(dem.health().numpy()) == [0, HEALTH_NONFINITE, HEALTH_RUNAWAY]
    dem.simulate(5)
    flags = dem.health().numpy()
    assert flags[0] == 0 and flags[1] & HEALTH_NONFINITE  # the NaN did not leak into env 0
    assert np.isfinite(dem.state_numpy()["pos"][0]).all()


def test_particles_cannot_leave_the_bed_and_are_counted():
    mat = dirt()
    dem = SoilDEM(2, 2, mat, BOX)
    pos = np.array([[[0.0, 0.0, -0.5], [0.2, 0.0, -0.5]], [[0.0, 0.0, -0.5], [0.2, 0.0, -0.5]]])
    vel = np.zeros_like(pos)
    vel[1, 1] = [40.0, 0.0, 0.0]  # env 1 particle 1 tunnels through x_max within one substep
    dem.dt = 0.02
    dem.set_state(pos, vel)
    dem.substep()
    st = dem.state_numpy()
    assert st["pos"][1, 1, 0] <= BOX["x_max"] - R + 1e-6
    assert st["vel"][1, 1, 0] <= 0.0
    flags = dem.health().numpy()
    assert flags[0] == 0 and flags[1] & HEALTH_OUT_OF_BED


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("mask_dtype", [wp.int32, wp.bool])
def test_restore_envs_copies_bank_into_masked_envs_only(mask_dtype, device):
    mat = dirt()
    rng = np.random.default_rng(4)
    n = 8
    beds = random_spheres(2, n, rng, z_range=(-0.85, -0.5))
    bank = BedBank(beds, np.zeros_like(beds), np.zeros_like(beds), np.full((2, n), R), device=device)
    dem = SoilDEM(3, n, mat, BOX, device=device)
    dem.set_state(random_spheres(3, n, rng), rng.normal(0, 0.3, size=(3, n, 3)))
    dem.simulate(20)
    before = dem.state_numpy()
    lists_before = dem.nbr_index.numpy()[:, :n].copy()
    dem.out_of_bed_count.assign(np.array([1, 1, 1], np.int32))
    mask = wp.array(np.array([0, 1, 1]).astype(np.bool_ if mask_dtype == wp.bool else np.int32), dtype=mask_dtype,
                    device=device)
    dem.restore_envs(mask, bank, wp.array(np.array([0, 1, 0], np.int32), dtype=wp.int32, device=device))
    after = dem.state_numpy()
    assert np.array_equal(after["pos"][0], before["pos"][0]) and np.array_equal(after["vel"][0], before["vel"][0])
    assert np.array_equal(after["pos"][1], bank.pos[1]) and np.array_equal(after["pos"][2], bank.pos[0])
    assert np.all(after["vel"][1:] == 0)
    assert list(dem.out_of_bed_count.numpy()) == [1, 0, 0]
    # restored rows got fresh lists (history cleared), env 0 kept its own; then all run on normally
    assert np.all(dem.nbr_tspring.numpy()[:, n:] == 0)
    assert_brute_force_lists(dem, [1, 2])
    assert np.array_equal(dem.nbr_index.numpy()[:, :n], lists_before)
    dem.simulate(10)
    assert dem.health().numpy()[1] == 0


# --------------------------------------------------------------------------------------------------
@pytest.mark.gpu
@pytest.mark.skipif(not cuda_available(), reason="needs CUDA")
def test_cuda_graph_capture_matches_eager_and_cpu():
    """The substep captured in a CUDA graph replays the eager GPU run; and agrees with CPU where present."""
    mat = dirt()
    rng = np.random.default_rng(5)
    n = 30
    pos = random_spheres(2, n, rng)
    vel = rng.normal(0, 0.5, size=(2, n, 3))
    eager = SoilDEM(2, n, mat, BOX, device="cuda:0")
    eager.set_state(pos, vel)
    graphed = SoilDEM(2, n, mat, BOX, device="cuda:0")
    graphed.set_state(pos, vel)
    k = 4
    graphed.simulate(k)  # warm-up: loads the module before capture
    eager.simulate(k)
    with wp.ScopedCapture(device="cuda:0") as cap:
        graphed.simulate(k)
    for _ in range(5):
        wp.capture_launch(cap.graph)
    eager.simulate(5 * k)
    wp.synchronize_device("cuda:0")
    assert np.array_equal(graphed.pos.numpy(), eager.pos.numpy())  # gather style: deterministic
    assert graphed.health().numpy().tolist() == [0, 0]
    assert float(np.abs(eager.vel.numpy()).max()) > 0.01  # it did move
    if wp.is_cpu_available():
        cpu = SoilDEM(2, n, mat, BOX, device="cpu")
        cpu.set_state(pos, vel)
        cpu.simulate(6 * k)
        assert np.allclose(eager.pos.numpy(), cpu.pos.numpy(), atol=1e-3)


# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("max_neighbors", [32, 5])
def test_rebuild_matches_brute_force_lists_and_carries_history_by_neighbour(max_neighbors):
    """The rebuild gives each particle its brute-force neighbours sorted by index (the ``max_neighbors`` lowest of
    them, the rest counted as overflow, when full) and each slot the history its
    neighbour had in a known old list (zero for a new contact); old entries of pairs now apart vanish."""
    mat = dirt(polydispersity=0.1)
    sim_cfg = {"neighbor": {"skin": 2.0, "max_neighbors": max_neighbors}}  # wide skin: ~10-20 neighbours
    rng = np.random.default_rng(7)
    n_envs, n = 2, 30
    pos = random_spheres(n_envs, n, rng, z_range=(-0.9, -0.2)).reshape(-1, 3)
    rad = (R * (1 + rng.uniform(-0.1, 0.1, size=n_envs * n))).astype(np.float32)
    dem = SoilDEM(n_envs, n, mat, BOX, sim_cfg)
    dem.set_state(pos, radius=rad)
    p = dem.pos.numpy().astype(np.float64)
    r = dem.radius.numpy().astype(np.float64)
    N = n_envs * n
    gap = np.linalg.norm(p[:, None] - p[None], axis=2) - r[:, None] - r[None]
    same_env = (np.arange(N)[:, None] // n) == (np.arange(N)[None] // n)
    assert np.abs(gap - dem.cutoff_extra)[same_env].min() > 1e-5  # no pair at the cut-off: exact reference
    true_nbrs = [np.flatnonzero(same_env[i] & (gap[i] < dem.cutoff_extra) & (np.arange(N) != i)) for i in range(N)]

    # a known old list per particle: half of its neighbours (every other one) and 2 particles now apart,
    # sorted by index, history encoding (particle, neighbour)
    old_idx = np.zeros((max_neighbors, N), np.int32)
    old_cnt = np.zeros(N, np.int32)
    old_t = np.zeros((max_neighbors, N, 3), np.float32)
    old_r = np.zeros((max_neighbors, N, 3), np.float32)
    history = {}
    for i in range(N):
        env = i // n
        apart = [j for j in range(env * n, (env + 1) * n) if j != i and j not in true_nbrs[i]]
        old = np.sort(np.concatenate([true_nbrs[i][::2], rng.choice(apart, 2, replace=False)]))[:max_neighbors]
        old_cnt[i] = len(old)
        old_idx[: len(old), i] = old
        for s, j in enumerate(old):
            history[i, j] = ((i, j, 1.0), (-1.0, j, i))
            old_t[s, i], old_r[s, i] = history[i, j]
    dem.nbr_index.assign(old_idx)
    dem.nbr_count.assign(old_cnt)
    dem.nbr_tspring.assign(old_t)
    dem.nbr_rspring.assign(old_r)
    dem.overflow_count.zero_()
    dem.rebuild_neighbors()

    idx, cnt = dem.nbr_index.numpy(), dem.nbr_count.numpy()
    t, rs = dem.nbr_tspring.numpy(), dem.nbr_rspring.numpy()
    overflow = np.zeros(n_envs, np.int64)
    carried = fresh = 0
    for i in range(N):
        lst = idx[: cnt[i], i]
        assert cnt[i] == min(len(true_nbrs[i]), max_neighbors)
        # all of them, or when full the max_neighbors lowest indices (whatever order the grid visits them in)
        assert np.array_equal(lst, true_nbrs[i][:max_neighbors])
        overflow[i // n] += max(0, len(true_nbrs[i]) - max_neighbors)
        for s, j in enumerate(lst):
            want_t, want_r = history.get((i, j), ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            assert np.array_equal(t[s, i], np.float32(want_t)), (i, s, j)
            assert np.array_equal(rs[s, i], np.float32(want_r)), (i, s, j)
            carried += (i, j) in history
            fresh += (i, j) not in history
    assert carried > 100 and fresh > 100  # both cases exercised
    assert np.array_equal(dem.overflow_count.numpy(), overflow)
    if max_neighbors == 32:
        assert overflow.sum() == 0 and max(len(a) for a in true_nbrs) > 10
    else:
        assert overflow.sum() > 0


def test_max_neighbors_above_the_kernel_limit_is_a_config_error():
    from rockrl.util.errors import ConfigError
    from rockrl.sim.dem import MAX_NEIGHBORS_LIMIT

    with pytest.raises(ConfigError, match="max_neighbors"):
        SoilDEM(1, 4, dirt(), BOX, {"neighbor": {"max_neighbors": MAX_NEIGHBORS_LIMIT + 1}})


def thrown_grains(device, **neighbor):
    """Env 0: one layer of 16 grains at rest on the bottom; env 1: 16 grains thrown about (1 m/s). Sleep off: a
    sleeping grain is woken through its list, which the brute-force reference's lists do not reproduce."""
    rng = np.random.default_rng(11)
    n = 16
    pos = random_spheres(2, n, rng)
    gx, gy = np.meshgrid(np.linspace(-0.36, 0.36, 4), np.linspace(-0.36, 0.36, 4), indexing="ij")
    pos[0] = np.stack([gx.ravel(), gy.ravel(), np.full(n, -1.0 + R)], axis=1)
    vel = np.zeros((2, n, 3))
    vel[1] = rng.normal(0, 1.0, size=(n, 3))
    dem = SoilDEM(2, n, dirt(), BOX, {"neighbor": {"skin": 0.5, "max_speed": 6.0, **neighbor}}, device=device,
                  allow_sleep=False)
    dem.set_state(pos, vel)
    return dem


CONTACT_MARGIN = 1e-4  # m: the reference's lists also hold pairs this far beyond the cohesion gap (out of contact)


def brute_force_substep(dem):
    """The test reference of the neighbour search: a substep of ``dem`` whose lists are, before the forces, every
    pair of its env within r_i + r_j + cohesion_gap + CONTACT_MARGIN at the current positions (all pairs, numpy),
    sorted by index, each pair of the old list keeping its history and active bit, a new pair starting at zero. The
    lists hold every contact by construction (no grid, no skin, no rebuild schedule); the force sums run over the
    contacts in index order, so an engine whose lists hold every contact moves bitwise as this one."""
    n, e = dem.particles_per_env, dem.num_envs
    p, r = dem.pos.numpy().astype(np.float64), dem.radius.numpy().astype(np.float64)
    idx, cnt, act = dem.nbr_index.numpy(), dem.nbr_count.numpy(), dem.nbr_active.numpy()
    ts, rs = dem.nbr_tspring.numpy(), dem.nbr_rspring.numpy()
    new = [np.zeros_like(idx), np.zeros_like(cnt), np.zeros_like(act), np.zeros_like(ts), np.zeros_like(rs)]
    for env in range(e):
        cols = slice(env * n, (env + 1) * n)
        gap = np.linalg.norm(p[cols, None] - p[None, cols], axis=2) - r[cols, None] - r[None, cols]
        np.fill_diagonal(gap, np.inf)
        for i in range(env * n, (env + 1) * n):
            nbrs = env * n + np.flatnonzero(gap[i - env * n] < dem.soil_soil.cohesion_gap + CONTACT_MARGIN)
            assert len(nbrs) <= dem.max_neighbors
            old = {int(j): k for k, j in enumerate(idx[: cnt[i], i])}
            for s, j in enumerate(nbrs):
                new[0][s, i] = j
                k = old.get(int(j))
                if k is not None:
                    new[2][i] |= ((int(act[i]) >> k) & 1) << s
                    new[3][s, i], new[4][s, i] = ts[k, i], rs[k, i]
            new[1][i] = len(nbrs)
    for a, v in zip((dem.nbr_index, dem.nbr_count, dem.nbr_active, dem.nbr_tspring, dem.nbr_rspring), new):
        a.assign(v)
    dem.compute_forces()
    dem.integrate()


@pytest.mark.parametrize("check_interval", [1, 3])
@pytest.mark.parametrize("device", DEVICES)
def test_rebuild_gives_the_brute_force_motion_and_keeps_the_lists_of_resting_grains(device, check_interval):
    """The neighbour search against the brute-force reference (:func:`brute_force_substep`): every check_interval
    substeps a due env (a grain moved more than rebuild_trigger = skin/2 - max_speed dt (check_interval - 1) from its
    reference) renews the references of the grains that moved more than reset_distance, and the lists near them. At
    every substep each list is the brute-force one over the references and every grain is within skin/2 of its
    reference, so the lists hold every contact: the motion is the reference's to the bit, with no skin violation.
    References that stayed put are those of grains that moved less than reset_distance; the env at rest rebuilds no
    list. A copy whose lists are never renewed misses contacts and leaves the reference's motion: the comparison
    sees a missed neighbour."""
    engine, reference, stale = (thrown_grains(device, check_interval=check_interval) for _ in range(3))
    stale.rebuild_state.trigger = 1.0e30  # never due: the lists of set_state throughout
    assert 0.0 < engine.reset_distance == 0.25 * engine.rebuild_trigger
    assert engine.rebuild_trigger == pytest.approx(0.5 * engine.skin - 6.0 * engine.dt * (check_interval - 1))
    start = engine.pos_at_rebuild.numpy().copy()
    builds_at_rest = engine.list_builds.numpy()[:16].copy()
    kept_some = False
    for _ in range(160):
        ref_before, x = engine.pos_at_rebuild.numpy().copy(), engine.pos.numpy().copy()  # x: where the forces are taken
        brute_force_substep(reference)
        stale.simulate(1)
        engine.simulate(1)  # rebuild (if scheduled and due), forces at x, move
        assert_brute_force_lists(engine, range(2), at="pos_at_rebuild")
        ref = engine.pos_at_rebuild.numpy()
        assert np.linalg.norm(x - ref, axis=1).max() <= 0.5 * engine.skin + 1e-6  # no force beyond skin/2
        renewed = np.any(ref != ref_before, axis=1)
        assert np.array_equal(ref[renewed], x[renewed])  # a renewed reference is where its grain was
        kept_some |= bool(np.any(~renewed[16:] & np.any(x[16:] != ref[16:], axis=1)))
    assert kept_some  # the thrown env had rebuilds that kept some (moved) grains' references
    for k in ("pos", "vel", "omega"):
        assert np.array_equal(getattr(reference, k).numpy(), getattr(engine, k).numpy()), k
        assert not np.array_equal(getattr(reference, k).numpy(), getattr(stale, k).numpy()), k
    assert engine.skin_violation_count.numpy().tolist() == [0, 0]
    assert np.array_equal(engine.list_builds.numpy()[:16], builds_at_rest)  # the env at rest rebuilt no list
    assert np.array_equal(engine.pos_at_rebuild.numpy()[:16], start[:16])  # nor moved a reference
    assert not np.array_equal(engine.pos_at_rebuild.numpy()[16:], start[16:])  # the thrown one did
    from rockrl.util.errors import ConfigError

    too_long = int(np.ceil(0.5 * engine.skin / (6.0 * engine.dt))) + 1
    with pytest.raises(ConfigError, match="sim.neighbor.check_interval"):
        SoilDEM(1, 4, dirt(), BOX, {"neighbor": {"check_interval": too_long}}, device=device)
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="sim.neighbor.reset_share"):
            SoilDEM(1, 4, dirt(), BOX, {"neighbor": {"reset_share": bad}}, device=device)


@pytest.mark.parametrize("device", DEVICES)
def test_rebuild_of_a_due_env_renews_only_the_lists_within_reach_of_a_moved_reference(device):
    """120 grains per env in which a few are carried elsewhere (out of one group into another) and many
    creep less than reset_distance: after each rebuild of the due envs the lists are the brute-force ones over the
    references, the creeping grains keep theirs, every grain with a changed reference within its cut-off (before or
    after) has a new list, and the grains farther than the reach box from every changed reference keep theirs. An env
    restored from a bed bank (REBUILD_ALL) renews every reference and list."""
    r = 0.06
    mat = dirt(radius=r, polydispersity=0.1)
    rng = np.random.default_rng(5)
    n_envs, n = 2, 120
    dem = SoilDEM(n_envs, n, mat, BOX, {"neighbor": {"skin": 0.5, "max_neighbors": 32}}, device=device)
    dem.set_state(random_spheres(n_envs, n, rng, r=1.1 * r, z_range=(-0.9, 0.5)))
    box_reach = (2 * mat.max_radius + dem.cutoff_extra) + 2 * dem.cell_size  # past any cell of the reach box
    for round_ in range(4):
        x = dem.pos.numpy().astype(np.float64)
        ref = dem.pos_at_rebuild.numpy().astype(np.float64)
        builds = dem.list_builds.numpy().copy()
        carried = rng.choice(n, 3, replace=False) + n * (round_ % 2)  # 3 grains of one env to a new place
        x[carried] = random_spheres(1, 3, rng, r=0.0, z_range=(-0.9, 0.5))[0]
        creep = rng.random(n_envs * n) < 0.5
        creep[carried] = False
        step = rng.normal(size=(n_envs * n, 3))
        x[creep] = ref[creep] + 0.9 * dem.reset_distance * step[creep] / np.linalg.norm(step[creep], axis=1)[:, None]
        dem.pos.assign(x.astype(np.float32))
        dem.rebuild_due.assign(np.array([1, 1], np.int32))  # both envs due: one with grains carried, one with creep
        dem.rebuild_neighbors(only_due=True)
        new_ref = dem.pos_at_rebuild.numpy().astype(np.float64)
        assert_brute_force_lists(dem, range(n_envs), at="pos_at_rebuild")
        assert np.array_equal(new_ref[creep], ref[creep].astype(np.float32))
        assert np.allclose(new_ref[carried], x[carried], atol=1e-6)
        rebuilt = dem.list_builds.numpy() != builds
        r_cut = 2 * mat.max_radius + dem.cutoff_extra
        near = np.zeros(n_envs * n, bool)
        far = np.ones(n_envs * n, bool)
        for j in carried:
            same = np.arange(n_envs * n) // n == j // n
            for pj in (ref[j], new_ref[j]):
                d_old, d_new = np.linalg.norm(ref - pj, axis=1), np.linalg.norm(new_ref - pj, axis=1)
                near |= same & (np.minimum(d_old, d_new) < r_cut)
                far &= ~same | (np.minimum(d_old, d_new) > box_reach)
        assert np.all(rebuilt[near]) and not np.any(rebuilt[far]), round_
        assert near.sum() >= 6 and far.sum() > n  # both kinds exercised, and the other env rebuilt nothing
    # an env restored from a bank: every reference moves to its grain, every list is new (brute force at pos), though
    # its grains are within reset_distance of their references (a due env's rebuild would keep the lists, now cleared)
    bed = dem.pos_at_rebuild.numpy().reshape(n_envs, n, 3)[:1] + np.float32([0.0, 0.0, 0.2 * dem.reset_distance])
    bank = BedBank(bed, np.zeros_like(bed), np.zeros_like(bed), dem.radius.numpy().reshape(n_envs, n)[:1],
                   device=device)
    builds = dem.list_builds.numpy().copy()
    dem.restore_envs(wp.array(np.int32([1, 0]), device=device), bank, wp.zeros(n_envs, dtype=wp.int32, device=device))
    assert np.all(dem.list_builds.numpy()[:n] == builds[:n] + 1) and np.array_equal(dem.list_builds.numpy()[n:], builds[n:])
    assert np.array_equal(dem.pos_at_rebuild.numpy()[:n], dem.pos.numpy()[:n])
    assert_brute_force_lists(dem, [0])


@pytest.mark.parametrize("plane", ["bottom", "wall"])
def test_a_grain_pressed_onto_the_bed_box_by_three_crushed_contacts_worth_stays_in_it(plane):
    """The bed box's planes do not yield as a grain does: a grain pushed onto the bottom (or a side wall) with the
    force of three grain contacts at their crush limit (3 k_n crush_overlap, what a grain under a force chain
    carries; here a body force along the plane's outward normal) rests at the overlap F / k_n = 3 x crush_overlap
    (0.9 r), inside the box. With the grains' crush limit on the plane too, it held k_n crush_overlap and the grain
    sank through and was put back."""
    mat = dirt()
    force = 3.0 * mat.k_normal * mat.crush_overlap
    g = force / mat.mass_of(R)  # ~580 g: the body force that presses it
    depth = R - 3.0 * mat.crush_overlap  # the centre's distance from the plane in equilibrium, started there at rest
    if plane == "bottom":
        gravity, start, axis, face = (0.0, 0.0, -g), [0.0, 0.0, -1.0 + depth], 2, -1.0
    else:
        gravity, start, axis, face = (-g, 0.0, 0.0), [BOX["x_min"] + depth, 0.0, -0.5], 0, BOX["x_min"]
    dem = SoilDEM(1, 1, mat, BOX, {"neighbor": {"max_speed": 10.0}}, gravity=gravity, allow_sleep=False)
    dem.set_state(np.array([start]))
    dem.simulate(int(20 * mat.contact_time / dem.dt))  # the dashpot settles it in a few contact times
    overlap = R - abs(float(dem.state_numpy()["pos"][0, 0, axis]) - face)
    assert overlap == pytest.approx(3.0 * mat.crush_overlap, rel=0.02)
    assert overlap < R and int(dem.out_of_bed_count.numpy()[0]) == 0
