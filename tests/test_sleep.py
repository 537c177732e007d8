"""Sleeping grains (sim.sleep, rockrl.sim.dem): a settled bed falls asleep and then does not move at all; a moving
grain wakes its list neighbours at once, and the bed's response to it matches the bed with sleeping off; a wake
zone (a body's reach) keeps its grains awake; the kernels run over a list of exactly the awake grains."""

from __future__ import annotations

import numpy as np
import pytest

from rockrl.config import compose
from rockrl.util.errors import ConfigError
from rockrl.sim.bed import BedBank
from rockrl.sim.dem import SoilDEM
from rockrl.sim.materials import SoilMaterial

from devices import DEVICES  # the physics tests also run on the GPU: each compares sleep on and off on one device

SUBSTEPS = 150  # 0.19 s at sim=ci: the bank's bed is settled, so most grains fall asleep well within it


def soil(sleep: bool, device: str = "cpu", extra=(), **over):
    cfg = compose(["sim=ci", f"sim.sleep.enabled={str(sleep).lower()}", *[f"sim.sleep.{k}={v}" for k, v in over.items()],
                   *extra])
    sim = cfg.sim
    mat = SoilMaterial.for_sim(cfg.material, sim)
    bank = BedBank.get_or_build(mat, sim, device)
    dem = SoilDEM(1, bank.particles_per_env, mat, sim.bed, sim, device=device)
    import warp as wp

    dem.restore_envs(wp.array([1], dtype=wp.int32, device=device), bank, wp.array([0], dtype=wp.int32, device=device))
    return dem


@pytest.fixture(scope="module", params=DEVICES)
def asleep_and_awake(request):
    beds = soil(True, request.param), soil(False, request.param)
    for b in beds:
        b.simulate(SUBSTEPS)
    return beds


def test_settled_bed_falls_asleep_and_then_does_not_move(asleep_and_awake):
    dem = asleep_and_awake[0]
    share = float(dem.sleeping_share()[0])
    assert share > 0.5, share
    q = dem.quiet_steps.numpy()
    pos0, vel0 = dem.pos.numpy().copy(), dem.vel.numpy()
    asleep = q >= dem.sleep_after
    assert np.all(vel0[asleep] == 0.0) and np.all(dem.omega.numpy()[asleep] == 0.0)
    dem.simulate(5)
    still = asleep & (dem.quiet_steps.numpy() >= dem.sleep_after)
    assert still.mean() > 0.5 * asleep.mean()
    assert np.array_equal(dem.pos.numpy()[still], pos0[still])  # to the bit: nothing integrates a sleeping grain


def test_warp_share_counts_groups_of_32_all_asleep(asleep_and_awake):
    """The GPU-relevant share: a group of 32 consecutive grains counts only when every one sleeps."""
    dem = asleep_and_awake[0]
    assert 0.0 < dem.sleeping_warp_share() <= float(dem.sleeping_share()[0])  # Z-ordered beds sleep in blocks
    assert asleep_and_awake[1].sleeping_warp_share() == 0.0  # sleep off
    saved = dem.quiet_steps.numpy().copy()
    groups = dem.num_particles // 32
    q = np.full(dem.num_particles, dem.sleep_after, np.int32)  # every grain asleep ...
    q[5] = 0  # ... but one lane of group 0,
    q[32 * 3 + 31] = 3  # one of group 3 (quiet, not yet asleep),
    q[32 * groups:] = 0  # and the partial last group, which is not counted
    dem.quiet_steps.assign(q)
    assert dem.sleeping_warp_share() == pytest.approx((groups - 2) / groups)
    dem.quiet_steps.assign(saved)


def test_sleeping_bed_is_the_awake_bed_at_rest(asleep_and_awake):
    """Dropping the sub-speed jitter moves no grain by more than a few hundredths of a radius."""
    on, off = asleep_and_awake
    d = np.linalg.norm(on.pos.numpy() - off.pos.numpy(), axis=1)
    assert d.max() < 0.05 * on.material.particle_radius, d.max()


@pytest.mark.parametrize("device", DEVICES)
def test_a_moving_grain_wakes_its_neighbours_and_the_bed_answers_as_if_awake(device):
    on, off = soil(True, device), soil(False, device)
    for b in (on, off):
        b.simulate(SUBSTEPS)
    pos = off.pos.numpy().copy()  # (numpy() of a CPU array is a view; of a CUDA one, a copy)
    top = int(np.argmax(pos[:, 2] - 0.1 * np.abs(pos[:, 0] - pos[:, 0].mean())))  # a surface grain, mid-bed
    kick = np.array([0.0, 0.0, -1.5], np.float32)  # m/s into the bed
    for b in (on, off):
        v = b.vel.numpy()
        v[top] = kick
        b.vel.assign(v)
    q = on.quiet_steps.numpy()
    q[top] = 0  # what integrate writes for a grain that moved
    on.quiet_steps.assign(q)
    nbrs = on.nbr_index.numpy()[: on.nbr_count.numpy()[top], top]
    assert np.any(q[nbrs] >= on.sleep_after)  # some of its neighbours were asleep
    on.simulate(1)
    assert np.all(on.quiet_steps.numpy()[nbrs] < on.sleep_after)  # all awake after one substep
    r = on.material.particle_radius
    for _ in range(4):
        on.simulate(10)
        off.simulate(10)
        d = np.linalg.norm(on.pos.numpy() - off.pos.numpy(), axis=1)
        assert d.max() < 0.05 * r, d.max()
    moved = np.linalg.norm(off.pos.numpy() - pos, axis=1)
    assert moved[top] > 0.03 * r and (moved > 0.003 * r).sum() > 5, (moved[top], (moved > 0.003 * r).sum())  # a real push


@pytest.mark.parametrize("device", DEVICES)
def test_wake_zone_keeps_its_grains_awake(device):
    import warp as wp

    dem = soil(True, device)
    pos = dem.pos.numpy()
    centre = pos.mean(axis=0)
    half = np.array([0.5, 0.3, 0.2])
    rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), 0.6)  # an oriented box, as the bucket's
    frame = wp.array([wp.transform(wp.vec3(*centre.astype(float)), rot)], dtype=wp.transform, device=device)
    dem.set_wake_zones(frame, wp.array([wp.vec3(*half)], dtype=wp.vec3, device=device), 1)
    dem.simulate(SUBSTEPS)
    # a quiet grain falls asleep in integrate wherever it is; in a zone the next force evaluation wakes it
    dem.compute_forces()
    c, s_ = np.cos(0.6), np.sin(0.6)
    d = dem.pos.numpy() - centre
    local = np.stack([c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)  # R(z, 0.6)^T d
    inside = np.all(np.abs(local) <= half + dem.radius.numpy()[:, None], axis=1)
    q = dem.quiet_steps.numpy()
    assert inside.sum() > 10 and np.all(q[inside] < dem.sleep_after)
    assert (q[~inside] >= dem.sleep_after).mean() > 0.5


@pytest.mark.parametrize("device", DEVICES)
def test_awake_list_holds_the_awake_grains_in_index_order_and_looped_launches_give_the_same_bed(device):
    """The force, integrate and soil-body kernels run over a list of the awake grains: on a kicked bed with a wake
    zone, a mix of sleeping and awake grains all along, the list holds exactly the awake grains after the wake check,
    in index order, each once. The list's launches and the rebuilds as capped grids of threads looping over the
    grains (sim.blocks_per_sm; CUDA only, the CPU ignores it) change which thread computes a grain, not what it
    computes: the same bed to the bit."""
    import warp as wp

    beds = (soil(True, device), soil(True, device, extra=["sim.blocks_per_sm=1"]))
    assert [b.awake_list for b in beds] == [1, 1]
    assert (beds[1].awake_max_blocks > 0) == device.startswith("cuda")
    beds[1].awake_max_blocks = beds[1].sparse_max_blocks = 1  # one block of 256 threads looping over the grains
    centre = beds[0].pos.numpy().mean(axis=0)
    for b in beds:
        b.simulate(SUBSTEPS)
        frame = wp.array([wp.transform(wp.vec3(*centre.astype(float)), wp.quat_identity())], dtype=wp.transform,
                         device=device)
        b.set_wake_zones(frame, wp.array([wp.vec3(0.4, 0.3, 0.2)], dtype=wp.vec3, device=device), 1)
        v = b.vel.numpy()
        v[:: 97] = np.array([0.3, 0.0, -1.0], np.float32)  # kicks all over the bed, each waking its neighbours
        b.vel.assign(v)
        q = b.quiet_steps.numpy()
        q[:: 97] = 0
        b.quiet_steps.assign(q)
    share = []
    for _ in range(6):
        for b in beds:
            b.simulate(10)
        share.append(float(beds[0].sleeping_share()[0]))
        for k in ("pos", "vel", "omega", "quiet_steps", "force", "nbr_tspring", "nbr_active"):
            assert np.array_equal(getattr(beds[0], k).numpy(), getattr(beds[1], k).numpy()), k
    assert 0.1 < min(share) and max(share) < 0.95, share  # a mix of sleeping and awake grains all along
    c = beds[0]
    c.compute_forces()  # the list: every grain awake after the wake check, in index order, each once
    ids, (n_awake, n_asleep) = c.awake_ids.numpy(), c.awake_count.numpy()
    assert n_awake + n_asleep == c.num_particles
    awake = c.quiet_steps.numpy() < c.sleep_after
    assert np.array_equal(ids[:n_awake], np.nonzero(awake)[0])


@pytest.mark.parametrize("key,value", [("speed", 0.0), ("after", 1)])
def test_bad_sleep_config_is_an_error_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=f"sim.sleep.{key}"):
        soil(True, **{key: value})


@pytest.mark.parametrize("value", [-1, 2.5, "true"])
def test_bad_blocks_per_sm_is_an_error_naming_the_key(value):
    with pytest.raises(ConfigError, match="sim.blocks_per_sm"):
        soil(True, extra=[f"sim.blocks_per_sm={value}"])
