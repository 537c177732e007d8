"""Simulator faults by kind: the detectors flag a constructed faulty state and stay quiet on a normal bed,
the episode record counts a persisting flag once per episode, and the soak's device-side probes agree with a
brute-force numpy check (CPU, sim=ci; the probe check also on CUDA)."""

from __future__ import annotations

import numpy as np
import pytest

from devices import DEVICES
from rockrl.config import compose
from rockrl.sim.world import FAULT_KINDS, PROBE_KEYS, World, fault_kind_counts


@pytest.fixture(scope="module")
def world():
    return World(compose(["sim=ci"]), device="cpu", num_envs=4)


def _wake(w: World, i: int) -> None:
    """Grain i awake: a sleeping grain is not integrated (it cannot move, so it cannot leave the box)."""
    q = w.soil.quiet_steps.numpy()
    q[i] = 0
    w.soil.quiet_steps.assign(q)


def _point_inside_bucket_steel(w: World) -> np.ndarray:
    """A point in the middle of the shell plate (body 0), bucket frame: a face centre of its inside, half the plate
    thickness in along the inward normal (the slabs are outward wound)."""
    b = w.bucket
    faces = np.flatnonzero(b.body_ids == 0)
    # the face whose outward normal points most into the cavity (towards the cavity centre): the shell's inside
    centres = b.vertices[b.faces[faces]].mean(axis=1)
    to_cavity = b.cavity_centre - centres
    score = np.einsum("ij,ij->i", b.face_normals[faces], to_cavity / np.linalg.norm(to_cavity, axis=1, keepdims=True))
    f = int(np.argmax(score))
    return centres[f] - 0.5 * b.plate_thickness * b.face_normals[faces[f]]


def _to_world(xform: np.ndarray, p: np.ndarray) -> np.ndarray:
    t, q = xform[:3].astype(float), xform[3:].astype(float)  # warp transform: p, quat (x, y, z, w)
    u, s = q[:3], q[3]
    return t + 2.0 * np.dot(u, p) * u + (s * s - np.dot(u, u)) * p + 2.0 * s * np.cross(u, p)


def test_detectors_flag_constructed_faults_in_their_env_only_and_stay_quiet_on_a_settled_bed(world):
    w = world
    w.reset_all_default()
    for _ in range(3):  # the rock falls onto the settled bed: nothing to report
        w.step()
    assert w.health.numpy().tolist() == [0, 0, 0, 0]
    assert w.episode_flags.numpy().tolist() == [0, 0, 0, 0]
    P, S = w.particles_per_env, w.spheres_per_env

    # env 1: the rock below the rigid bed bottom
    pos = w.rock_pos.numpy()
    pos[1, 2] = w.z_floor - 0.6
    w.rock_pos.assign(pos)
    # env 2: the grain nearest the x_min wall pushed through it by two radii (its centre beyond the wall)
    soil_pos = w.soil.pos.numpy()
    i = 2 * P + int(np.argmin(soil_pos[2 * P:3 * P, 0]))
    soil_pos[i, 0] = w.x_min - 0.05
    w.soil.pos.assign(soil_pos)
    _wake(w, i)
    # env 3: a rock clump sphere's centre inside the bucket's shell plate (the bucket held in the air above the rock)
    xf = w.bucket_xform.numpy()[3]
    target = _to_world(xf, _point_inside_bucket_steel(w))
    k = int(np.argmin(np.where(w.sphere_radius.numpy()[3 * S:4 * S] > 0, w.sphere_radius.numpy()[3 * S:4 * S], 9)))
    arm = w.sphere_pos.numpy()[3 * S + k] - w.rock_pos.numpy()[3]
    pos = w.rock_pos.numpy()
    pos[3] = target - arm
    w.rock_pos.assign(pos)
    w.rock_vel.zero_()  # (at rest: the faults above are what is tested, not a runaway)
    w.step()

    h = w.health.numpy()
    kinds = [{k for k, bit in FAULT_KINDS.items() if v & bit} for v in h]
    assert kinds[0] == set(), kinds
    # (the bottom's penalty spring, infinitely deep, then throws the rock up through the soil: runaways follow)
    assert "rock_below_bed" in kinds[1], kinds
    assert "grain_put_back" in kinds[2] and "rock_below_bed" not in kinds[2], kinds
    assert int(w.soil.out_of_bed_count.numpy()[2]) >= 1 and w.soil.out_of_bed_count.numpy()[[0, 1, 3]].sum() == 0
    assert "rock_through_bucket" in kinds[3], kinds
    assert h[1] & World.FATAL_FLAGS and not h[3] & (1 << 13)  # below the bed ends the episode
    # the episode's flags hold every kind seen since the reset, and a masked reset clears them (only there)
    ep = w.episode_flags.numpy()
    assert (ep & h).tolist() == h.tolist()
    assert fault_kind_counts(ep)["any"] == 3
    w.set_reset_inputs(mask=np.array([0, 1, 0, 0], np.int32), geometry=np.zeros(4, np.int32),
                       density=np.full(4, 2000.0, np.float32), rock_xy=np.tile([-9.5, 0.0], (4, 1)).astype(np.float32),
                       rock_rot=np.tile([0, 0, 0, 1.0], (4, 1)).astype(np.float32),
                       q0=w.q.numpy(), bed_index=np.zeros(4, np.int32))
    w.reset()
    ep2 = w.episode_flags.numpy()
    assert ep2[1] == 0 and ep2[2] == ep[2] and ep2[3] == ep[3]


def test_fault_kind_counts_decode_every_bit():
    flags = [0, FAULT_KINDS["grain_put_back"], FAULT_KINDS["grain_put_back"] | FAULT_KINDS["rock_fault"],
             FAULT_KINDS["rock_through_bucket"]]
    c = fault_kind_counts(np.asarray(flags, np.float32))  # as the episode record carries them
    assert c["grain_put_back"] == 2 and c["rock_fault"] == 1 and c["rock_through_bucket"] == 1 and c["any"] == 3
    assert c["soil_nonfinite"] == 0 and set(c) == set(FAULT_KINDS) | {"any"}
    assert len(set(FAULT_KINDS.values())) == len(FAULT_KINDS) and max(FAULT_KINDS.values()) < 2**24  # exact in float32


def test_a_persisting_flag_counts_once_per_episode():
    from rockrl.task.env import make_env
    from rockrl.train import fault_columns

    env = make_env(compose(["sim=ci", "task.horizon=4"]), num_envs=2, device="cpu")
    w = env.world
    td = env.reset()
    P = w.particles_per_env
    soil_pos = w.soil.pos.numpy()
    i = int(np.argmin(soil_pos[:P, 0]))  # env 0: a grain through the x_min wall, put back at the first step
    soil_pos[i, 0] = w.x_min - 0.05
    w.soil.pos.assign(soil_pos)
    _wake(w, i)
    ended = []
    for _ in range(8):  # two episodes each
        td = env.rand_step(td)
        nxt = td["next"]
        done = nxt["done"].reshape(-1)
        if done.any():
            ended.append(nxt["episode", "fault_flags"].reshape(-1)[done].numpy().copy())
            # the put-back count stays above 0 until the reset: the flag is set at every step of the episode
            assert (w.health.numpy()[0] & FAULT_KINDS["grain_put_back"]) != 0 or len(ended) > 1
        td = env.maybe_reset(env.step_mdp(td))
    assert len(ended) == 2
    first, second = ended
    assert fault_kind_counts(first[0:1])["grain_put_back"] == 1 and first[1] == 0
    assert second.tolist() == [0.0, 0.0]  # the reset cleared env 0's flags and counter: a fresh bed
    cols = fault_columns(np.concatenate(ended))
    assert cols["fault_episodes"] == 1 and cols["fault_episodes_grain_put_back"] == 1
    assert cols["fault_episodes_rock_fault"] == 0


@pytest.mark.parametrize("sleep", [False, True], ids=["awake", "sleep"])
@pytest.mark.parametrize("device", DEVICES)
def test_probes_match_a_brute_force_check(device, sleep):
    w = World(compose(["sim=ci", f"sim.sleep.enabled={str(sleep).lower()}"]), device=device, num_envs=2)
    w.enable_probes()
    w.q_speed_cmd.assign(np.tile([[-0.3, 0.3, 0.2]], (2, 1)).astype(np.float32))
    for _ in range(4):
        w.step()
    w.reset_probes()
    w._launch_probes()  # on the state as it is now
    got = dict(zip(PROBE_KEYS, w.probe_max.numpy().T))
    P = w.particles_per_env
    pos = w.soil.pos.numpy().astype(np.float64).reshape(2, P, 3)
    rad = w.soil.radius.numpy().astype(np.float64).reshape(2, P)
    vel = w.soil.vel.numpy().astype(np.float64).reshape(2, P, 3)
    # with sleep the probe runs over the force kernel's awake list (the sleepers are at rest)
    awake = np.zeros(2 * P, bool)
    if sleep:
        awake[w.soil.awake_ids.numpy()[:int(w.soil.awake_count.numpy()[0])]] = True
        assert 0 < awake.sum() < 2 * P  # some of the bed asleep, the grains the bucket moves awake
    else:
        awake[:] = True
    awake = awake.reshape(2, P)
    for e in range(2):
        a = awake[e]
        d = np.linalg.norm(pos[e][a][:, None] - pos[e][None], axis=-1)
        ov = (rad[e][a][:, None] + rad[e][None] - d) / np.minimum(rad[e][a][:, None], rad[e][None])
        ov[np.arange(a.sum()), np.flatnonzero(a)] = -np.inf
        assert got["overlap_soil_soil"][e] == pytest.approx(max(ov.max(), 0.0), abs=1e-4)
        x = pos[e][a]
        walls = np.stack([x[:, 2] - w.z_floor, x[:, 0] - w.x_min, w.x_max - x[:, 0], x[:, 1] + w.y_half,
                          w.y_half - x[:, 1]], 1)
        assert got["overlap_soil_wall"][e] == pytest.approx(
            max(((rad[e][a][:, None] - walls) / rad[e][a][:, None]).max(), 0), abs=1e-4)
        assert got["grain_speed"][e] == pytest.approx(np.linalg.norm(vel[e][a], axis=1).max(), rel=1e-5)
        assert got["rock_speed"][e] == pytest.approx(np.linalg.norm(w.rock_vel.numpy()[e]), rel=1e-5)
    assert np.all(got["cylinder_load_ratio"] > 0.05)  # the linkage's own weight on the boom at least
    assert np.all(got["cylinder_load_ratio"] < 5.0)


def test_eval_summary_counts_fault_episodes_by_kind():
    from rockrl.evaluate import summarise

    base = {"success": 1.0, "return": 1.0, "length": 10.0}
    rows = [dict(base, fault_flags=0.0, sim_fault=0.0, grains_put_back=0.0),
            dict(base, fault_flags=float(FAULT_KINDS["grain_put_back"]), sim_fault=0.0, grains_put_back=3.0),
            dict(base, fault_flags=float(FAULT_KINDS["rock_fault"] | FAULT_KINDS["skin_violation"]), sim_fault=1.0,
                 grains_put_back=0.0)]
    s = summarise(rows)
    assert s["fault_episodes"]["any"] == 2 and s["fault_episodes"]["rock_fault"] == 1
    assert s["fault_episodes"]["skin_violation"] == 1 and s["fault_episodes"]["grain_put_back"] == 1
    assert s["sim_fault_episodes"] == 1 and s["grains_put_back"] == 3
    assert "fault_episodes" not in summarise([base])  # rows without the record (teleop): no fault keys


# The first 110 steps of the soak's bang-bang driver (python -m rockrl.bench part=soak sim=ci num_envs=4 seed=0;
# every cylinder at +-1, as packed sign bits, step x env x cylinder) on which env 1 put a grain back at step 106:
# the bucket pressed onto the bed bottom crushed a grain pinched under it through the bottom. Fixed by the
# bucket's ground one largest grain radius above the bottom (World.bucket_floor_z).
BANG_BANG_PUT_BACK = (
    "95b9dd9ddbddbddbfdbfdbfdbfdbddbddbdfbdfbdfbdfbdfbdfbdfbdfbffbffbffbffbffbdf2df2df2dfadfefdefdefdef9e"
    "f9ef9efbefbefbef3ef3ef3ef2e72e72e72e72e72e72e72e32e32e32c32c3253ad3a93b93b93b83b83b83b83b8bb8b98b983"
    "983987d87f87f85f85f85f057055455455455755655651651651e59e59e49e616616616e16c12c1241a41a41a41ac1ac1a81"
    "a81a81a81a81a81a81a81281281291")


def test_the_bang_bang_input_that_crushed_a_grain_through_the_bed_bottom_puts_none_back():
    import torch
    from tensordict import TensorDict

    from rockrl.config import resolve_runtime
    from rockrl.task.env import make_env

    bits = np.unpackbits(np.frombuffer(bytes.fromhex(BANG_BANG_PUT_BACK), np.uint8))[:110 * 4 * 3]
    actions = (2.0 * bits.astype(np.float32) - 1.0).reshape(110, 4, 3)
    env = make_env(resolve_runtime(compose(["sim=ci", "device=cpu", "seed=0", "sim.num_envs=4"])))
    w = env.world
    assert w.bucket_floor_z == pytest.approx(w.z_floor + w.material.max_radius)
    w.enable_probes()
    env.set_seed(1)  # the soak's seed for bang_bang at seed=0
    td = env.reset()
    for a in actions:
        td.set("action", torch.from_numpy(a))
        nxt = env._step(td)
        done = nxt["done"].reshape(4)
        td = env._reset(TensorDict({"_reset": done.reshape(4, 1)}, batch_size=[4]))
    assert w.soil.out_of_bed_count.numpy().tolist() == [0, 0, 0, 0]
    assert w.episode_flags.numpy().tolist() == [0, 0, 0, 0]
    probe = dict(zip(PROBE_KEYS, w.probe_max.numpy()[1]))
    assert probe["overlap_soil_wall"] < 0.8 and probe["overlap_soil_bucket"] < 0.8, probe  # were 1.0 and 1.04
