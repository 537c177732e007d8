"""Benchmarks. ``python -m rockrl.bench [overrides]``, a Hydra app of conf/bench.yaml (soil part: soil DEM throughput).

Soil part: particle-updates/s (particles x substeps / s) of :class:`rockrl.sim.dem.SoilDEM` on a settled
bed (bed bank, cached) of ``num_envs`` envs, median of ``repeats`` timed runs after a warm-up, with device
synchronisation; on CUDA the substep loop is captured once in a CUDA graph and graph launches are timed.
Baseline measured in the same run: a naive all-pairs kernel (each particle tests every particle of its env
with the same contact law, no history, no grid) + the same integrator.

Keys (all optional; conf/bench.yaml): device=auto|cpu|cuda:0  num_envs=N (cpu 2, cuda 4096)  substeps=50
sim=default|ci  material=dirt|sand  repeats=5  naive=1|0  out=FILE.json; any group or dotted override of conf/config.yaml
(``sim.neighbor.skin=0.4``). Lists are Hydra lists, quoted in the shell: ``'num_envs=[256,1024]'``. A key left null
takes its part's value in ``by_part`` (conf/bench.yaml: the counts and defaults quoted here).

Soak (``part=soak``): ``'drivers=[uniform,bang_bang,policy]'`` (default all three: uniform random commands, bang-bang
+-1 on every cylinder flipping with probability ``switch_prob`` (0.05) per step, a freshly initialised PPO actor of
the ppo config sampling at std 1), each for ``steps`` control steps per env (default 100) or ``env_steps`` over all
envs, ``num_envs`` envs (cpu 4, cuda 4096) at ``sim`` (default), episodes reset as they end; ``seed`` (0). It reports
per driver the fault episodes by kind, grains put back, list overflows, skin violations, the largest overlaps (a
fraction of a radius), grain and rock speeds (against sim.neighbor.max_speed), cylinder load over relief, whether the
rock went through the bucket or the bed bottom (:func:`bench_soak`); prints a table, ``out=FILE.json`` the report.

World part (``part=world``): for a list ``'num_envs=[256,1024,...]'``: control steps/s of the whole World (soil +
rock + bucket + machine, ``steps`` control steps per timed run, graph-captured on CUDA), rockrl.train's
steps/s with the PPO update (``train=0`` skips; ``train_iters=N`` iterations of 32 steps per env, default 2, the
first not timed; ``policy=CKPT`` starts it from trained weights, a policy that digs; with ``policy_steps=N`` also
the env-steps/s of that policy acting over N steps, no update), the soil's naive ratio (``naive=0`` skips; where
its soil-only bed does not fit beside the device's other memory, ``naive_skipped`` says so instead), GPU memory
and the kernel share of one control step (CUDA only; ``profile=0`` skips). Dotted keys are config overrides of the
world (e.g. ``sim.dt_fraction=0.15 sim.neighbor.skin=0.75``), also applied to the train figure.
``out=FILE.json`` keys: device, commit, overrides, runs[] with num_envs, env_steps_per_s, train_steps_per_s,
particle_updates_per_s, naive_ratio, gpu_mem_gb, kernel_profile, policy_env_steps_per_s (with policy_steps; with
profile also policy_run_kernel_profile, the kernels while the policy acts, and policy_host_ms_per_step; on CUDA
policy_world_env_steps_per_s and policy_kernel_profile: the world alone on the bed the policy dug),
list_overflows and skin_violations (soil
particles over max_neighbors / past half the skin between two rebuilds: both
must stay 0 for the lists to be exact; summed over the warm-up and the timed steps), fault_envs ({kind: envs with a
simulator fault of that kind, rockrl.sim.world.FAULT_KINDS; any}).
"""

from __future__ import annotations

import contextlib
import gc
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp
from omegaconf import DictConfig

from rockrl.util.errors import CheckpointError, ConfigError, RockRLError, is_out_of_memory, out_of_memory_message
from rockrl.util.jsonio import write_json
from rockrl.sim.contact import ContactMaterial, contact_force
from rockrl.sim.dem import (INTEGRATE_KERNELS, BedBox, Grains, ImplicitDashpots, RebuildState, SleepState, SoilDEM,
                             plane_contact_wrench)
from rockrl.sim.warp_utils import make_struct, resolve_device

CONF = Path(__file__).resolve().parents[1] / "conf"


@wp.kernel
def naive_soil_forces_kernel(grains: Grains, soil_soil: ContactMaterial, soil_ground: ContactMaterial,
                             soil_wall: ContactMaterial, box: BedBox, gravity: wp.vec3, dt: float):
    """All pairs within contact range inside the env (O(P^2) per env), no contact history."""
    i = wp.tid()
    first = (i // grains.particles_per_env) * grains.particles_per_env
    xi = grains.pos[i]
    vi = grains.vel[i]
    wi = grains.omega[i]
    ri = grains.radius[i]
    mi = 1.0 / grains.inv_mass[i]
    f = mi * gravity
    t = wp.vec3(0.0)
    for j in range(first, first + grains.particles_per_env):
        if j == i:
            continue
        d = xi - grains.pos[j]
        dist = wp.length(d)
        rj = grains.radius[j]
        overlap = ri + rj - dist
        if overlap > -soil_soil.cohesion_gap and dist > 0.0:
            n = d / dist
            arm_i = ri - 0.5 * overlap
            v_j = grains.vel[j] + wp.cross(grains.omega[j], (rj - 0.5 * overlap) * n)
            v_rel = (vi + wp.cross(wi, -arm_i * n)) - v_j
            c = contact_force(soil_soil, n, overlap, v_rel, 1.0 / (grains.inv_mass[i] + grains.inv_mass[j]),
                              wp.vec3(0.0), dt)
            f += c.force
            t += wp.cross(-arm_i * n, c.force)
    zero = wp.vec3(0.0)
    cw = plane_contact_wrench(soil_ground, wp.vec3(0.0, 0.0, 1.0), xi[2] - box.z_bottom, ri, vi, wi, mi, zero, zero, dt)
    f += cw.force
    t += cw.torque
    cw = plane_contact_wrench(soil_wall, wp.vec3(1.0, 0.0, 0.0), xi[0] - box.x_min, ri, vi, wi, mi, zero, zero, dt)
    f += cw.force
    cw = plane_contact_wrench(soil_wall, wp.vec3(-1.0, 0.0, 0.0), box.x_max - xi[0], ri, vi, wi, mi, zero, zero, dt)
    f += cw.force
    cw = plane_contact_wrench(soil_wall, wp.vec3(0.0, 1.0, 0.0), xi[1] + box.y_half, ri, vi, wi, mi, zero, zero, dt)
    f += cw.force
    cw = plane_contact_wrench(soil_wall, wp.vec3(0.0, -1.0, 0.0), box.y_half - xi[1], ri, vi, wi, mi, zero, zero, dt)
    f += cw.force
    grains.force[i] = f
    grains.torque[i] = t


def naive_substep(dem: SoilDEM) -> None:
    """The naive forces, then SoilDEM's integrator over every grain with no list checks (a rebuild trigger and skin
    bar that never fire), no sleep and explicit dashpots, on dem's own arrays."""
    wp.launch(naive_soil_forces_kernel, dem.num_particles, inputs=[
        dem.grains, dem.soil_soil, dem.soil_ground, dem.soil_wall, dem.box, dem.gravity, dem.dt], device=dem.device)
    r, sl = dem.rebuild_state, dem.sleep
    rebuild = make_struct(RebuildState, pos_at_rebuild=r.pos_at_rebuild, list_builds=r.list_builds, due=r.due,
                          generation=r.generation, trigger=1e30, reset_distance=0.0, half_skin=1e30)
    sleep = make_struct(SleepState, after=0, speed=0.0, quiet_steps=sl.quiet_steps, awake_flag=sl.awake_flag,
                        awake_rank=sl.awake_rank, awake_ids=sl.awake_ids, awake_count=sl.awake_count)
    dashpots = make_struct(ImplicitDashpots, enabled=0, damp_lin=dem.damp_lin, damp_ang=dem.damp_ang)
    wp.launch(INTEGRATE_KERNELS[0], dem.num_particles, inputs=[
        dem.grains, dem.box, dashpots, rebuild, sleep, dem.counters, dem.dt], device=dem.device)


def load_sim_cfg(name: str = "default"):
    """conf/sim/default.yaml overlaid with conf/sim/<name>.yaml (no Hydra)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(CONF / "sim" / "default.yaml")
    if name != "default":
        path = CONF / "sim" / f"{name}.yaml"
        if not path.exists():
            raise ConfigError(f"sim: unknown sim config {name!r} (no file {path})")
        cfg = OmegaConf.merge(cfg, OmegaConf.load(path))
    cfg.pop("defaults", None)
    return cfg


def _time_runs(run, device: str, repeats: int) -> float:
    """Median seconds of ``run()`` over ``repeats`` synchronised runs (after one warm-up run)."""
    run()
    wp.synchronize_device(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _settled_soil(material, sim_cfg, num_envs: int, device: str):
    from rockrl.sim.bed import BedBank

    bank = BedBank.get_or_build(material, sim_cfg, device)
    # sim.sleep off: a settled bed would sleep in full, and this bench times the substep of every grain
    dem = SoilDEM(num_envs, bank.particles_per_env, material, sim_cfg.bed, sim_cfg, device=device, allow_sleep=False)
    dem.set_state(np.take(bank.pos, np.arange(num_envs) % bank.size, axis=0),
                  np.take(bank.vel, np.arange(num_envs) % bank.size, axis=0),
                  np.take(bank.omega, np.arange(num_envs) % bank.size, axis=0),
                  np.take(bank.radius, np.arange(num_envs) % bank.size, axis=0))
    return dem


def bench_soil(device: str = "auto", num_envs: int = 2, substeps: int = 50, sim: str = "default",
               material: str = "dirt", repeats: int = 5, naive: bool = True, sim_cfg=None, material_cfg=None) -> dict:
    """Particle-updates/s of the soil substep on a settled bed, and of the naive baseline (same run). ``sim_cfg`` and
    ``material_cfg`` (composed configs, e.g. the bench's) replace conf/sim/<sim>.yaml and conf/material/<material>.yaml."""
    from rockrl.sim.materials import SoilMaterial, load_material_cfg

    device = resolve_device(device)
    cfg = sim_cfg if sim_cfg is not None else load_sim_cfg(sim)
    mat = SoilMaterial.for_sim(material_cfg if material_cfg is not None else load_material_cfg(material), cfg)
    dem = _settled_soil(mat, cfg, int(num_envs), device)
    substeps = int(substeps)
    n = dem.num_particles

    def soil_run():
        dem.simulate(substeps)

    graph = None
    if wp.get_device(device).is_cuda:
        dem.simulate(dem.check_interval)  # load modules before capture
        with wp.ScopedCapture(device=device) as cap:
            dem.simulate(substeps)
        graph = cap.graph

        def soil_run():  # noqa: F811
            wp.capture_launch(graph)

    seconds = _time_runs(soil_run, device, repeats)
    health = dem.health().numpy()
    result = {
        "device": str(wp.get_device(device)), "device_name": wp.get_device(device).name,
        "num_envs": int(num_envs), "particles_per_env": dem.particles_per_env, "num_particles": n,
        "substeps": substeps, "dt": dem.dt, "check_interval": dem.check_interval,
        "material": material, "sim": sim, "cuda_graph": graph is not None,
        "seconds_per_substep": seconds / substeps,
        "particle_updates_per_s": n * substeps / seconds,
        "unhealthy_envs": int(np.count_nonzero(health)),
        "mean_speed": float(np.linalg.norm(dem.vel.numpy(), axis=1).mean()),
    }
    if naive:
        base = _settled_soil(mat, cfg, int(num_envs), device)
        naive_steps = max(1, min(substeps, 10))

        def naive_run():
            for _ in range(naive_steps):
                naive_substep(base)

        if graph is not None:
            naive_substep(base)
            with wp.ScopedCapture(device=device) as cap2:
                naive_run()
            g2 = cap2.graph

            def naive_run():  # noqa: F811
                wp.capture_launch(g2)

        naive_seconds = _time_runs(naive_run, device, max(1, min(repeats, 3)))
        result["naive_substeps"] = naive_steps
        result["naive_particle_updates_per_s"] = n * naive_steps / naive_seconds
        result["ratio"] = result["particle_updates_per_s"] / result["naive_particle_updates_per_s"]
    return result


@contextlib.contextmanager
def _world_step_replaced(world, step):
    """``world.step`` is ``step`` inside the block, the method again after it (also when the block fails)."""
    world.step = step
    try:
        yield
    finally:
        del world.step


PROFILE_STEPS = 5  # control steps per kernel profile: one step can miss or hold a burst of list rebuilds


def kernel_profile(world, run=None, steps: int = PROFILE_STEPS) -> dict:
    """Share of GPU time per kernel over ``steps`` eager (not graph-replayed) control steps of ``world``.

    Warp's activity timing (wp.timing_begin) sees the kernels of a graph only as one graph launch, so the world
    steps outside its graph here. ``run()`` takes one control step (default: the world's own; e.g. a policy's env
    step, which calls ``world.step`` and resets the envs that ended). Returns {kernel name: {"ms": per control
    step, "share": fraction, "launches": per control step}} sorted by time (every step of the grid is a Warp
    kernel, so all are in it); {} on CPU, where there is no CUDA activity timing (the steps run all the same)."""
    cuda = wp.get_device(world.device).is_cuda
    if cuda:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    try:
        with _world_step_replaced(world, world._control_step):
            for _ in range(int(steps)):
                (run or world.step)()
    finally:
        results = wp.timing_end() if cuda else None  # timing off again, also when a step fails
    if not cuda:
        return {}
    by_name: dict[str, list] = {}
    for r in results:
        name = str(r.name).split("(")[0]
        acc = by_name.setdefault(name, [0.0, 0])
        acc[0] += float(r.elapsed)
        acc[1] += 1
    total = sum(v[0] for v in by_name.values()) or 1.0
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][0])
    return {k: {"ms": v[0] / steps, "share": v[0] / total, "launches": v[1] / steps} for k, v in ranked}


def train_steps_per_s(device: str, num_envs: int, overrides=(), iterations: int = 2, policy: str | None = None) -> float:
    """Env steps/s of rockrl.train itself (collection + PPO update, ppo=gpu, no warm start) over its iterations
    after the first (which includes the CUDA-graph capture): their frames over their time. ``policy`` (a
    checkpoint, e.g. the shipped one) starts it from trained weights (``init_from``): a policy that digs, so the
    figure is that of real work (``iterations`` >= 2), where a fresh policy mostly waves the bucket in the air (with sim.sleep the
    difference matters: a bed nobody touches sleeps)."""
    import csv
    import tempfile

    from rockrl.config import compose
    from rockrl.train import train

    fpb = int(num_envs) * 32
    cfg = compose(list(overrides) + [
        "ppo=gpu", f"device={device}", f"sim.num_envs={num_envs}", "ppo.steps_per_env=32",
        f"ppo.total_steps={int(iterations) * fpb}", "ppo.demo_init.enabled=false", "logger.tensorboard=false",
        "logger.plots=false", "logger.progress_bar=false", "logger.checkpoint_interval=1000000"]
        + ([f"init_from={policy}"] if policy else []))
    with tempfile.TemporaryDirectory() as tmp:
        train(cfg, tmp)
        rows = list(csv.DictReader(open(Path(tmp) / "metrics.csv")))
    rates = [float(r["env_steps_per_s"]) for r in rows[1:]]  # equal frames per iteration: harmonic mean
    return len(rates) / sum(1.0 / x for x in rates)


def policy_steps_per_s(device: str, num_envs: int, overrides, policy: str, steps: int, warmup: int = 4,
                       profile: bool = False) -> dict:
    """Env steps/s of RockCaptureEnv with the checkpoint ``policy`` acting (deterministic, no PPO update; finished
    episodes reset as in collection), timed over ``steps`` control steps after ``warmup``: the rate of evaluation
    and of collection. Unlike the fixed command of bench_world the bucket digs, so with sim.sleep this is the
    env-steps/s to compare (how much of the bed sleeps depends on the work). Also the share of grains asleep after
    the timed steps (``policy_asleep_share``). With ``profile``: :func:`kernel_profile` over 5 more steps of the
    policy acting (``policy_run_kernel_profile``, {} on CPU) and the env's torch work, TorchRL and the actor alone
    (``policy_host_ms_per_step``: the world's step skipped, ms per control step); on CUDA also, on the bed as the
    policy left it, the world's graph replayed alone with the last commands, timed as bench_world times the fixed
    command (``policy_world_env_steps_per_s``: the physics without that torch work), and its
    :func:`kernel_profile` (``policy_kernel_profile``)."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rockrl.util.checkpoint import load_checkpoint
    from rockrl.config import compose, resolve_runtime
    from rockrl.task.env import make_env
    from rockrl.evaluate import policy_and_env, with_policy_observation

    ckpt = load_checkpoint(policy)
    cfg = resolve_runtime(compose(list(overrides) + [f"device={device}", f"sim.num_envs={num_envs}"]))
    cfg = with_policy_observation(cfg, ckpt)
    base = make_env(cfg)
    env, actor = policy_and_env(base, policy, ckpt, torch.device(cfg.device))
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        def run(k: int):
            nonlocal td
            for _ in range(k):
                _, td = env.step_and_maybe_reset(actor(td))

        run(int(warmup))  # includes the world's CUDA-graph capture
        soil = base.world.soil
        counts = lambda: (int(soil.list_builds.numpy().astype(np.int64).sum()),  # noqa: E731
                          soil.due_rebuilds())
        builds, rebuilds = counts()
        wp.synchronize_device(cfg.device)
        t0 = time.perf_counter()
        run(int(steps))
        wp.synchronize_device(cfg.device)
        seconds = time.perf_counter() - t0
    builds_after, rebuilds_after = counts()
    builds, rebuilds = builds_after - builds, rebuilds_after - rebuilds
    env_substeps = int(num_envs) * base.world.substeps * int(steps)
    out = {"policy_env_steps_per_s": int(num_envs) * int(steps) / seconds, "policy_steps": int(steps),
           "policy_asleep_share": float(soil.sleeping_share().mean()),
           # Verlet lists built per grain per control step over the timed steps (resets' rebuilds included)
           "policy_list_builds_per_grain_step": builds / (soil.num_particles * int(steps)),
           # the share of (env, substep) pairs whose env was due (each due rebuild advances the env's generation),
           # and the share of a due env's lists that its rebuild renewed: together how the rebuild's work is spread
           "policy_due_share": rebuilds / env_substeps,
           "policy_lists_renewed_per_due_rebuild": builds / max(1, rebuilds * soil.particles_per_env)}
    if profile:
        # the kernels of the policy's own steps (episodes reset as they fall due), the world eager: with the world
        # alone's profile below, it says whether the gap between the two figures is in the world's work
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out["policy_run_kernel_profile"] = kernel_profile(base.world, lambda: run(1))
    if profile and wp.get_device(cfg.device).is_cuda:
        k = 10  # timed as bench_world times the fixed command: the median of 3 synchronised runs of k steps

        def world_alone():
            for _ in range(k):
                base.world.step()

        out["policy_world_env_steps_per_s"] = int(num_envs) * k / _time_runs(world_alone, cfg.device, 3)
        out["policy_kernel_profile"] = kernel_profile(base.world)
    if profile:
        # the env's torch work, TorchRL and the actor per control step with the world's step skipped (same
        # state, resets as they fall due): what the policy figure pays on top of the world alone, where it is not
        # overlapped with the world's graph (TorchRL's done.any() syncs once per step). Timed last: the episodes
        # it ends get fresh beds, and the world alone above is to step the beds the policy dug
        with _world_step_replaced(base.world, lambda: None), torch.no_grad(), \
                set_exploration_type(ExplorationType.DETERMINISTIC):
            out["policy_host_ms_per_step"] = 1e3 * _time_runs(lambda: run(10), cfg.device, 3) / 10
    env.close()
    return out


def bench_world(device: str = "auto", num_envs_list=(256,), steps: int = 30, overrides=(), repeats: int = 3,
                naive: bool = True, train: bool = True, profile: bool = True, on_row=None, train_iterations: int = 2,
                policy: str | None = None, policy_steps: int = 0) -> list:
    """The full World (soil + rock + bucket + machine) for each ``num_envs``.

    Per num_envs: env_steps_per_s (60 Hz control steps summed over envs; median of ``repeats`` synchronised
    runs of ``steps`` control steps after a warm-up that also captures the CUDA graph), particle_updates_per_s
    (soil particles x substeps / s), gpu_mem_gb (device memory in use after the runs); with ``train``
    train_steps_per_s (rockrl.train's collection + PPO update, :func:`train_steps_per_s`); with ``naive`` the
    soil substep's particle-updates/s and the naive all-pairs kernel's in the same run (``naive_ratio``, soil
    part: the world's time is ~all soil); with ``profile`` the GPU kernel share of one control step; with ``policy``
    and ``policy_steps`` > 0 the env-steps/s of that policy acting (:func:`policy_steps_per_s`).
    ``on_row(rows so far)`` is called after each num_envs (so a sweep cut short keeps what it measured).
    """
    from rockrl.config import compose
    from rockrl.sim.world import World, fault_kind_counts

    if train and int(train_iterations) < 2:
        raise ConfigError(f"train_iters: must be >= 2 (the first iteration is not timed), got {train_iterations}")
    device = resolve_device(device)
    cfg = compose(list(overrides) + [f"device={device}"])
    out = []
    for n in num_envs_list:
        w = World(cfg, device=device, num_envs=int(n))
        cmd = np.tile(np.array([[0.0, -0.1, 0.05]], np.float32), (int(n), 1))
        w.q_speed_cmd.assign(cmd)
        w.step()
        w.step()

        def run(world=w):  # bound now: ``w`` is deleted below, before the next num_envs
            for _ in range(int(steps)):
                world.step()

        seconds = _time_runs(run, device, repeats)
        mem = None
        if wp.get_device(device).is_cuda:
            import torch

            free, total = torch.cuda.mem_get_info()
            mem = (total - free) / 1e9
        row = {
            "num_envs": int(n), "particles_per_env": w.particles_per_env, "substeps": w.substeps,
            "check_interval": w.soil.check_interval, "cuda_graph": w.graph is not None,
            "env_steps_per_s": int(n) * int(steps) / seconds,
            "particle_updates_per_s": int(n) * int(steps) * w.particles_per_env * w.substeps / seconds,
            "gpu_mem_gb": mem, "unhealthy_envs": int(np.count_nonzero(w.health.numpy() & World.FATAL_FLAGS)),
            "dt": w.soil.dt, "list_overflows": int(w.soil.overflow_count.numpy().sum()),
            "skin_violations": int(w.soil.skin_violation_count.numpy().sum()),
            # sim.sleep: the share of grains asleep at the end; this bench's fixed command barely touches the bed,
            # so with sleep on it runs faster than episodes do (train_steps_per_s is the honest figure then)
            "asleep_share": float(w.soil.sleeping_share().mean()),
            "asleep_warp_share": w.soil.sleeping_warp_share(),
            # envs with a fault of each kind since their reset (rockrl.sim.world.FAULT_KINDS; "any": of any kind)
            "fault_envs": fault_kind_counts(w.episode_flags.numpy()),
        }
        if profile:
            row["kernel_profile"] = kernel_profile(w)
        del w, run  # ``run`` holds the world too: both go, so the soil-only bed below has the world's memory
        gc.collect()
        if naive:
            try:
                soil = bench_soil(device=device, num_envs=int(n), substeps=10, repeats=3, naive=True, sim_cfg=cfg.sim)
            except Exception as exc:  # the extra bed does not fit: keep the world's figures, say why no ratio
                if not is_out_of_memory(exc):
                    raise
                row["naive_skipped"] = out_of_memory_message(exc)
                print(f"  num_envs={n}: no naive ratio, {row['naive_skipped']}")
            else:
                row["soil_particle_updates_per_s"] = soil["particle_updates_per_s"]
                row["naive_particle_updates_per_s"] = soil["naive_particle_updates_per_s"]
                row["naive_ratio"] = soil["ratio"]
        if policy and int(policy_steps) > 0:
            row.update(policy_steps_per_s(device, int(n), overrides, policy, int(policy_steps), profile=profile))
        if train:
            row["train_steps_per_s"] = train_steps_per_s(device, int(n), overrides, train_iterations, policy)
            row["train_iterations"], row["train_policy"] = int(train_iterations), policy
        out.append(row)
        if on_row is not None:
            on_row(out)
    return out


# --------------------------------------------------------------------------------------------------
# soak (part=soak): the hardest inputs, and every fault counted
# --------------------------------------------------------------------------------------------------
SOAK_DRIVERS = ("uniform", "bang_bang", "policy")


def soak_driver(name: str, num_envs: int, device, gen, switch_prob: float = 0.05, ppo_cfg=None):
    """``f(td) -> action`` (N, 3) in [-1, 1] for one soak driver: ``uniform`` (each step a fresh uniform command per
    cylinder), ``bang_bang`` (every cylinder at -1 or +1, each flipping with probability ``switch_prob`` per step:
    full-speed reversals at random), ``policy`` (a freshly initialised PPO actor, rockrl.learn.ppo.make_actor with
    ``ppo_cfg``, sampling with its std set to 1; clipped to [-1, 1] as the env does)."""
    import torch

    N = int(num_envs)
    if name == "uniform":
        return lambda td: torch.rand((N, 3), generator=gen, device=device) * 2.0 - 1.0
    if name == "bang_bang":
        sign = torch.where(torch.rand((N, 3), generator=gen, device=device) < 0.5, -1.0, 1.0)

        def bang_bang(td):
            flip = torch.rand((N, 3), generator=gen, device=device) < switch_prob
            sign.copy_(torch.where(flip, -sign, sign))
            return sign.clone()

        return bang_bang
    if name == "policy":
        from rockrl.learn import ppo as P

        actor = P.make_actor(17, 3, ppo_cfg, device)
        P.set_log_std(actor, 0.0)  # std exp(0) = 1 on every cylinder

        def policy(td):  # (loc, scale) from the observation, sampled with the soak's generator
            with torch.no_grad():
                out = actor.get_dist_params(td.select("observation").clone())
                noise = torch.randn(out["loc"].shape, generator=gen, device=device)
                return (out["loc"] + out["scale"] * noise).clamp(-1.0, 1.0)

        return policy
    raise ConfigError(f"drivers: unknown driver {name!r} (known: {', '.join(SOAK_DRIVERS)})")


SOAK_QUANTILES = (0.5, 0.99)  # of the per-env maxima: is the soak's largest value one env's or common?


def probe_spread(per_env) -> dict:
    """Over the envs, per World.PROBE_KEYS column of ``per_env`` ([envs, keys], each env's maximum over its
    episodes): ``quantiles`` {key: the SOAK_QUANTILES of the envs' maxima} and ``argmax_env`` {key: the env that holds
    the largest} (an env runs several episodes one after another, so this names the env, not the episode)."""
    import torch

    from rockrl.sim.world import PROBE_KEYS

    q = torch.quantile(per_env.float(), torch.tensor(SOAK_QUANTILES, device=per_env.device), dim=0)  # [quantiles, keys]
    q, arg = q.T.cpu().tolist(), per_env.argmax(0).cpu().tolist()
    return {"quantiles": dict(zip(PROBE_KEYS, q)), "argmax_env": dict(zip(PROBE_KEYS, arg))}


def bench_soak(device: str = "auto", num_envs: int | None = None, steps: int = 100, sim: str = "default",
               drivers=SOAK_DRIVERS, overrides=(), seed: int = 0, switch_prob: float = 0.05, on_driver=None,
               env_steps: int | None = None) -> dict:
    """``steps`` control steps (or ``env_steps`` over all envs, rounded up to whole steps) of ``num_envs`` envs (RockCaptureEnv, episodes reset as they end, the paper's
    randomisation) per driver (:func:`soak_driver`), with the world's probes on (World.enable_probes). Everything is
    accumulated on the device (torch / Warp) and read once per driver, at its end: no host sync per step, and the
    world's step stays the graph replay on CUDA. Per driver: episodes (ended + the ones still running at the end),
    fault_episodes {kind: episodes with a fault of that kind, any}, grains_put_back, list_overflows and
    skin_violations (summed over the episodes), max_overlap {pair: the largest overlap in any substep as a fraction
    of a radius, World.PROBE_KEYS}, max_grain_speed, max_rock_speed (CoM) and max_rock_point_speed (a clump sphere)
    in m/s and as a share of sim.neighbor.max_speed, max_cylinder_load_ratio (the largest contact load on a cylinder
    over its relief setting, per substep: a stalled cylinder holds 1, beyond it the valve drives the cylinder back),
    probe_env_quantiles / probe_argmax_env (:func:`probe_spread`: whether a maximum is one env's or common),
    rock_through_bucket / rock_below_bed (whether any episode had one), clean (no fault, grain put back, overflow or
    skin violation). ``on_driver(report)`` after each driver (so a long soak cut short keeps what it measured)."""
    import torch
    from tensordict import TensorDict

    from rockrl.config import compose, resolve_runtime
    from rockrl.task.env import make_env
    from rockrl.sim.world import FAULT_KINDS, PROBE_KEYS

    for name in drivers:
        if name not in SOAK_DRIVERS:
            raise ConfigError(f"drivers: unknown driver {name!r} (known: {', '.join(SOAK_DRIVERS)})")
    if int(steps) < 1 or (env_steps is not None and int(env_steps) < 1):
        raise ConfigError(f"steps: must be >= 1, got {env_steps if env_steps is not None else steps}")
    if not 0.0 <= float(switch_prob) <= 1.0:
        raise ConfigError(f"switch_prob: must be in [0, 1], got {switch_prob}")
    device = resolve_device(device)
    ov = [f"sim={sim}", f"device={device}", f"seed={int(seed)}"] + list(overrides)
    if num_envs is not None:
        ov.append(f"sim.num_envs={int(num_envs)}")
    cfg = resolve_runtime(compose(ov))
    env = make_env(cfg)
    w = env.world
    w.enable_probes()
    N, dev = env.num_envs, env.device
    if env_steps is not None:
        steps = -(-int(env_steps) // N)
    names = list(FAULT_KINDS)
    bits = torch.tensor([FAULT_KINDS[k] for k in names] + [sum(FAULT_KINDS.values())], dtype=torch.int64, device=dev)
    views = w.torch_views()
    overflow = wp.to_torch(w.soil.overflow_count)
    skin = wp.to_torch(w.soil.skin_violation_count)
    max_speed = float(cfg.sim.neighbor.max_speed)
    report = {"device": device, "device_name": wp.get_device(device).name, "commit": current_commit(), "sim": sim,
              "overrides": list(overrides), "num_envs": N, "steps": int(steps), "env_steps_per_driver": N * int(steps),
              "seed": int(seed), "switch_prob": float(switch_prob), "particles_per_env": w.particles_per_env,
              "substeps": w.substeps, "max_speed_bar": max_speed, "runaway_speed_soil": 50.0,
              "runaway_speed_rock": float(w.contact.rock_max_speed), "fault_kinds": FAULT_KINDS, "drivers": []}
    for name in drivers:
        gen = torch.Generator(device=dev)
        gen.manual_seed(int(seed) * 1000 + SOAK_DRIVERS.index(name))  # a driver alone (drivers=x) replays
        act = soak_driver(name, N, dev, gen, float(switch_prob), cfg.ppo)
        env.set_seed(int(seed) * 1000 + SOAK_DRIVERS.index(name))
        td = env.reset()
        w.reset_probes()
        z = lambda: torch.zeros((), dtype=torch.int64, device=dev)  # noqa: E731
        faults = torch.zeros(len(names) + 1, dtype=torch.int64, device=dev)  # per kind, then any
        episodes, put_back, overflows, skins = z(), z(), z(), z()

        def count(mask):
            """Add the episodes of ``mask`` (their flags and counters since their reset) to the sums."""
            nonlocal episodes, put_back, overflows, skins
            flags = views["episode_flags"].to(torch.int64)
            faults.add_((((flags[:, None] & bits) != 0) & mask[:, None]).sum(0))
            episodes = episodes + mask.sum()
            put_back = put_back + torch.where(mask, views["grains_put_back"], 0).sum()
            overflows = overflows + torch.where(mask, overflow, 0).sum()
            skins = skins + torch.where(mask, skin, 0).sum()

        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(int(steps)):
            td.set("action", act(td))
            nxt = env._step(td)
            done = nxt.get("done").reshape(N)
            count(done)  # before the reset below clears their flags and counters
            # every step, whatever ended (none: a no-op on the device): no host sync asks whether any did
            td = env._reset(TensorDict({"_reset": done.reshape(N, 1)}, batch_size=[N], device=dev))
        count(env.step_count > 0)  # the episodes still running
        wp.synchronize_device(device)
        seconds = time.perf_counter() - t0
        per_env = wp.to_torch(w.probe_max)  # [envs, PROBE_KEYS]: each env's largest value over its episodes
        probe = dict(zip(PROBE_KEYS, per_env.amax(0).cpu().tolist()))
        spread = probe_spread(per_env)
        fe = dict(zip(names, faults[:-1].cpu().tolist()))
        fe_any = int(faults[-1])
        row = {"driver": name, "env_steps": N * int(steps), "wall_s": seconds, "env_steps_per_s": N * int(steps) / seconds,
               "episodes": int(episodes), "fault_episodes": {**fe, "any": fe_any},
               "grains_put_back": int(put_back), "list_overflows": int(overflows), "skin_violations": int(skins),
               "max_overlap": {k[len("overlap_"):]: probe[k] for k in PROBE_KEYS if k.startswith("overlap_")},
               "max_grain_speed": probe["grain_speed"], "max_rock_speed": probe["rock_speed"],
               "max_rock_point_speed": probe["rock_point_speed"],
               "grain_speed_ratio": probe["grain_speed"] / max_speed, "rock_speed_ratio": probe["rock_speed"] / max_speed,
               "max_cylinder_load_ratio": probe["cylinder_load_ratio"],
               "probe_env_quantiles": spread["quantiles"], "probe_argmax_env": spread["argmax_env"],
               "rock_through_bucket": fe["rock_through_bucket"] > 0, "rock_below_bed": fe["rock_below_bed"] > 0}
        row["clean"] = (fe_any == 0 and row["grains_put_back"] == 0 and row["list_overflows"] == 0
                        and row["skin_violations"] == 0)
        report["drivers"].append(row)
        if on_driver is not None:
            on_driver(report)
    env.close()
    return report


BENCH_KEYS = ("part", "device", "num_envs", "substeps", "repeats", "naive", "steps", "train", "train_iters", "profile",
              "policy", "policy_steps", "drivers", "env_steps", "switch_prob", "seed", "out", "by_part")
"""The bench's own keys (conf/bench.yaml); every other override (a group such as ``material=sand``, a dotted key such
as ``sim.neighbor.skin=0.4``) also composes the world's config in the world and soak parts."""


def world_overrides(task_overrides) -> list[str]:
    """The command line's overrides that are not the bench's own keys, nor ``sim=`` (passed on its own) nor Hydra's:
    what the world and soak parts add to the world's config."""
    out = []
    for o in task_overrides:
        key = o.lstrip("+~").partition("=")[0]
        if key.partition(".")[0] not in BENCH_KEYS and key != "sim" and not key.startswith("hydra"):
            out.append(o)
    return out


def run_bench(cfg, task_overrides=(), choices=None) -> int:
    """The bench of the composed conf/bench.yaml ``cfg`` (``task_overrides``: the command line's, ``choices``: the
    group options picked, Hydra's runtime.choices)."""
    choices = dict(choices or {})
    sim = str(choices.get("sim", "default"))
    part = cfg.part
    if part not in ("soil", "world", "soak"):
        raise ConfigError(f"part: must be soil, world or soak, got {part!r}")
    if part == "world":
        return _main_world(cfg, sim, world_overrides(task_overrides))
    if part == "soak":
        return _main_soak(cfg, sim, world_overrides(task_overrides))
    res = bench_soil(
        device=str(cfg.device),
        num_envs=_one_count(_by_part(cfg, "num_envs"), part),
        substeps=_int("substeps", cfg.substeps),
        sim=sim,
        material=str(choices.get("material", cfg.material.get("name", "dirt"))),
        repeats=_int("repeats", _by_part(cfg, "repeats")),
        naive=_flag(cfg.naive),
        sim_cfg=cfg.sim,
        material_cfg=cfg.material,
    )
    print(f"soil DEM on {res['device']} ({res['device_name']}): {res['num_envs']} envs x "
          f"{res['particles_per_env']} particles, {res['substeps']} substeps (dt {res['dt']:.3e} s, "
          f"lists checked every {res['check_interval']}, cuda graph {res['cuda_graph']})")
    print(f"  particle-updates/s        {res['particle_updates_per_s']:.3e}")
    if "naive_particle_updates_per_s" in res:
        print(f"  naive all-pairs updates/s {res['naive_particle_updates_per_s']:.3e}")
        print(f"  ratio                     {res['ratio']:.1f}x")
    if cfg.out is not None:
        Path(str(cfg.out)).parent.mkdir(parents=True, exist_ok=True)
        write_json(str(cfg.out), res)
        print(f"  wrote {cfg.out}")
    return 0


def _hydra_entry():
    from rockrl.config import tool_app

    return tool_app("bench", lambda cfg, hc: run_bench(cfg, list(hc.overrides.task), dict(hc.runtime.choices)))


def main(argv=None) -> int:
    """``python -m rockrl.bench [overrides]``: a Hydra app of conf/bench.yaml; returns the exit status (2 and one line
    ``error: ...`` for a bad key or value). ``--help`` prints the keys."""
    from rockrl.config import cli_status

    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(__doc__)
        return 0
    return cli_status(_hydra_entry(), argv)


def _by_part(cfg, key: str):
    """``cfg[key]``, or where it is null the part's value in ``by_part`` (conf/bench.yaml; a value per device kind,
    ``{cpu: .., cuda: ..}``, resolved for cfg.device)."""
    value = cfg[key]
    if value is None:
        value = cfg.by_part[cfg.part][key]
        if isinstance(value, DictConfig):
            value = value["cpu" if resolve_device(str(cfg.device)) == "cpu" else "cuda"]
    return value


def _int(key: str, value) -> int:
    if isinstance(value, bool):
        raise ConfigError(f"{key}: must be an integer, got {value!r}")
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: must be an integer, got {value!r}") from None


def _flag(value) -> bool:
    """A yes/no key: false, 0, no, off are no (Hydra reads naive=0 as 0, naive=false as False)."""
    return str(value).strip().lower() not in ("0", "false", "no", "off")


def _counts(value, default=(2,)) -> list[int]:
    """``num_envs`` as a list of env counts: a Hydra list ``[256,1024]`` or one count."""
    from omegaconf import ListConfig

    if value is None:
        return list(default)
    items = list(value) if isinstance(value, (list, tuple, ListConfig)) else [value]
    if not items:
        raise ConfigError("num_envs: must list at least one env count, got []")
    return [_int("num_envs", x) for x in items]


def _one_count(value, part: str) -> int | None:
    """``num_envs`` of the soil and soak parts: one count (or a list of one), null = the device's default."""
    if value is None:
        return None
    counts = _counts(value)
    if len(counts) != 1:
        raise ConfigError(f"num_envs: part={part} takes one env count (a list is for part=world), got {counts}")
    return counts[0]


def current_commit() -> str | None:
    """$ROCKRL_COMMIT when set (the GPU machine gets a copy of the working tree, whose .git, if any, is not
    this checkout's), else the short git commit of the checkout."""
    import os
    import subprocess

    if os.environ.get("ROCKRL_COMMIT"):
        return os.environ["ROCKRL_COMMIT"]
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=CONF.parent).stdout.strip()
    except OSError:
        out = ""
    return out or None


def _top_shares(profile: dict, k: int = 6) -> str:
    """The ``k`` largest kernels of a :func:`kernel_profile` and their shares, on one line."""
    return ", ".join(f"{name} {v['share']:.0%}" for name, v in list(profile.items())[:k])


def _total_ms(profile: dict) -> float:
    """GPU ms per control step of a :func:`kernel_profile`, all kernels."""
    return sum(v["ms"] for v in profile.values())


def _main_world(cfg, sim: str, forwarded) -> int:
    envs = _counts(_by_part(cfg, "num_envs"))
    dev = resolve_device(str(cfg.device))
    commit = current_commit()
    overrides = [f"sim={sim}"] + list(forwarded)
    out = None if cfg.out is None else str(cfg.out)

    def write(rows):
        if out is not None:
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            write_json(out, {"device": dev, "device_name": wp.get_device(dev).name, "commit": commit,
                             "sim": sim, "overrides": overrides[1:], "runs": rows})

    policy = None if cfg.policy is None else str(cfg.policy)
    if policy is not None:  # checked before the first row's world bench, not after it
        from rockrl.util.checkpoint import load_checkpoint

        try:
            load_checkpoint(policy)
        except CheckpointError as exc:
            raise ConfigError(f"policy: {policy}: {exc}") from None
    rows = bench_world(device=dev, num_envs_list=envs, steps=_int("steps", _by_part(cfg, "steps")),
                       overrides=overrides, repeats=_int("repeats", _by_part(cfg, "repeats")),
                       naive=_flag(cfg.naive), train=_flag(cfg.train), profile=_flag(cfg.profile), on_row=write,
                       train_iterations=_int("train_iters", cfg.train_iters), policy=policy,
                       policy_steps=_int("policy_steps", cfg.policy_steps))
    print(f"world on {dev} ({wp.get_device(dev).name}), {' '.join(overrides)}, commit {commit}")
    print("  num_envs  env-steps/s  train-steps/s  particle-updates/s  naive ratio  substeps  gpu_mem_gb")
    for r in rows:
        mem = "-" if r["gpu_mem_gb"] is None else f"{r['gpu_mem_gb']:.1f}"
        tr = f"{r['train_steps_per_s']:13.1f}" if "train_steps_per_s" in r else f"{'-':>13}"
        ratio = f"{r['naive_ratio']:10.1f}x" if "naive_ratio" in r else f"{'-':>11}"
        print(f"  {r['num_envs']:8d}  {r['env_steps_per_s']:11.1f}  {tr}  {r['particle_updates_per_s']:18.3e}  "
              f"{ratio}  {r['substeps']:8d}  {mem:>10}  (lists: {r['list_overflows']} overflows, "
              f"{r['skin_violations']} skin violations)")
        if "policy_env_steps_per_s" in r:
            print(f"      with the policy acting ({r['policy_steps']} steps): {r['policy_env_steps_per_s']:.1f} "
                  f"env-steps/s, {r['policy_asleep_share']:.2f} of the grains asleep, "
                  f"{r['policy_list_builds_per_grain_step']:.3f} lists built per grain and step (an env due in "
                  f"{r['policy_due_share']:.3f} of the substeps, renewing {r['policy_lists_renewed_per_due_rebuild']:.2f} "
                  f"of its lists)")
        if "policy_world_env_steps_per_s" in r:
            print(f"      its world alone (graph replay, the bed it left): {r['policy_world_env_steps_per_s']:.1f} "
                  f"env-steps/s; kernel share: {_top_shares(r['policy_kernel_profile'])}")
        if r.get("policy_run_kernel_profile"):
            print(f"      kernels while it acts: {_total_ms(r['policy_run_kernel_profile']):.1f} ms per step"
                  + (f" (the world alone: {_total_ms(r['policy_kernel_profile']):.1f})"
                     if r.get("policy_kernel_profile") else "")
                  + f"; kernel share: {_top_shares(r['policy_run_kernel_profile'])}")
        if "policy_host_ms_per_step" in r:
            print(f"      the env, TorchRL and the actor without the world: {r['policy_host_ms_per_step']:.2f} "
                  "ms per step")
        if r.get("kernel_profile"):
            print(f"      kernel share: {_top_shares(r['kernel_profile'])}")
    if out is not None:
        print(f"  wrote {out}")
    return 0


def _float(key: str, value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: must be a number, got {value!r}") from None


def _main_soak(cfg, sim: str, forwarded) -> int:
    dev = resolve_device(str(cfg.device))
    num_envs = _one_count(cfg.num_envs, "soak")  # null: the env's sim.num_envs, by_device of conf/config.yaml
    if cfg.env_steps is not None and cfg.steps is not None:
        raise ConfigError("steps: give steps (control steps per env) or env_steps (over all envs), not both")
    drivers = cfg.drivers if cfg.drivers is not None else list(SOAK_DRIVERS)
    drivers = [str(d).strip() for d in (drivers if not isinstance(drivers, str) else [drivers]) if str(d).strip()]
    steps = _int("steps", _by_part(cfg, "steps"))
    env_steps = None if cfg.env_steps is None else _int("env_steps", cfg.env_steps)
    out = None if cfg.out is None else str(cfg.out)

    def write(report):
        if out is not None:
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            Path(out).write_text(json.dumps(report, indent=2))

    rep = bench_soak(device=dev, num_envs=num_envs, steps=steps, env_steps=env_steps, sim=sim, drivers=drivers,
                     overrides=list(forwarded), seed=_int("seed", cfg.seed),
                     switch_prob=_float("switch_prob", cfg.switch_prob), on_driver=write)
    print(format_soak(rep))
    if out is not None:
        print(f"  wrote {out}")
    return 0


def format_soak(rep: dict) -> str:
    """The soak's table: one column per driver."""
    rows = rep["drivers"]
    bar = rep["max_speed_bar"]
    lines = [f"soak on {rep['device']} ({rep['device_name']}), sim={rep['sim']} {' '.join(rep['overrides'])}, "
             f"{rep['num_envs']} envs x {rep['steps']} steps per driver, commit {rep['commit']}",
             "  " + f"{'':34}" + "".join(f"{r['driver']:>14}" for r in rows)]

    def line(label, fn):
        lines.append("  " + f"{label:34}" + "".join(f"{fn(r):>14}" for r in rows))

    line("env steps", lambda r: f"{r['env_steps']}")
    line("env-steps/s", lambda r: f"{r['env_steps_per_s']:.0f}")
    line("episodes", lambda r: f"{r['episodes']}")
    line("fault episodes (any kind)", lambda r: f"{r['fault_episodes']['any']}")
    for k in rep["fault_kinds"]:
        line(f"  {k}", lambda r, k=k: f"{r['fault_episodes'][k]}")
    line("grains put back", lambda r: f"{r['grains_put_back']}")
    line("list overflows", lambda r: f"{r['list_overflows']}")
    line("skin violations", lambda r: f"{r['skin_violations']}")
    for k in rows[0]["max_overlap"] if rows else ():
        line(f"max overlap {k} [r]", lambda r, k=k: f"{r['max_overlap'][k]:.4f}")
    line(f"max grain speed [m/s] (bar {bar:g})", lambda r: f"{r['max_grain_speed']:.2f}")
    line("max rock speed [m/s] CoM", lambda r: f"{r['max_rock_speed']:.2f}")
    line("max rock point speed [m/s]", lambda r: f"{r['max_rock_point_speed']:.2f}")
    line("max cylinder load / relief", lambda r: f"{r['max_cylinder_load_ratio']:.2f}")
    if rows and "probe_env_quantiles" in rows[0]:  # the same maxima per env: median and 99th percentile over the envs
        pct = "/".join(f"p{100 * q:g}" for q in SOAK_QUANTILES)
        for k, label in (("cylinder_load_ratio", "cylinder load / relief"), ("rock_speed", "rock speed [m/s]"),
                         ("overlap_soil_rock", "overlap soil_rock [r]"), ("grain_speed", "grain speed [m/s]")):
            line(f"  {label}, env {pct}", lambda r, k=k: "/".join(f"{v:.2f}" for v in r["probe_env_quantiles"][k]))
    line("rock through bucket / bed bottom", lambda r: f"{'yes' if r['rock_through_bucket'] else 'no'} / "
                                                       f"{'yes' if r['rock_below_bed'] else 'no'}")
    line("clean", lambda r: "yes" if r["clean"] else "NO")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
