"""Multi-GPU PPO: one process (rank) per GPU, each with its own World/env and collector.

Two ways to start K ranks, both landing in :func:`rockrl.train.train` with the same config:

- ``torchrun --nproc_per_node=K -m rockrl.train ...``: torchrun sets RANK/WORLD_SIZE/LOCAL_RANK/MASTER_*;
- ``python -m rockrl.train distributed=true [distributed.nproc=K]``: :func:`launch` spawns K processes
  itself (torch.multiprocessing, start method spawn) with the same variables, on a free localhost port.

Per rank: device ``cuda:<local_rank>`` (or cpu), seeds ``seed + rank``, sim.num_envs envs. The initial
parameters are broadcast from rank 0; every minibatch's gradients are averaged over ranks (one flat
all-reduce, NCCL on CUDA, gloo on CPU) before grad-norm clipping and the Adam step, so the ranks hold the
same weights at every step (data-parallel PPO: the minibatch is K x ppo.minibatch_size samples). Rank 0
alone writes config.yaml, metrics.csv, TensorBoard and the checkpoint; the episode statistics it logs are
gathered from all ranks and the frame counts are summed over ranks. Without these variables (K = 1),
nothing here is used and training is the single-process pipeline.
"""

from __future__ import annotations

import hashlib
import os
import socket
from dataclasses import dataclass

import numpy as np
import torch

from rockrl.util.errors import ConfigError, require

TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class DistContext:
    """Where this process stands in the group; the default is a single process (no group)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None
    owns_group: bool = False  # this process initialised the group (destroy it at the end)

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def launched_ranks() -> tuple[int, int, int] | None:
    """(rank, world_size, local_rank) from torchrun's (or :func:`launch`'s) environment; None if absent."""
    if "WORLD_SIZE" not in os.environ:
        return None
    try:
        rank, world, local = (int(os.environ.get(k, "0")) for k in TORCHRUN_VARS)
    except ValueError:
        raise ConfigError(f"distributed: non-integer {', '.join(TORCHRUN_VARS)} in the environment") from None
    return rank, world, local


def rank_device(wanted: str | None, local_rank: int, world_size: int) -> str:
    """The device of a rank: ``cuda:<local_rank>`` for auto/cuda when CUDA is there, else cpu."""
    wanted = str(wanted or "auto")
    if wanted == "cpu":
        return "cpu"
    if wanted in ("auto", "cuda"):
        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    require(world_size == 1, "device", f"with {world_size} ranks each rank uses cuda:<local rank>; "
            "set device=auto (or cpu)", wanted)
    return wanted


def setup(cfg) -> DistContext:
    """Join the process group when launched with K > 1 ranks (idempotent); a single-process context otherwise."""
    ranks = launched_ranks()
    if ranks is None or ranks[1] <= 1:
        return DistContext()
    rank, world, local = ranks
    import torch.distributed as dist

    device = rank_device(cfg.get("device"), local, world)
    backend = str(cfg.distributed.backend) if "distributed" in cfg else "auto"
    if backend == "auto":
        backend = "nccl" if device.startswith("cuda") else "gloo"
    require(backend != "nccl" or device.startswith("cuda"), "distributed.backend", "nccl needs CUDA devices", backend)
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))
    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
        owns = os.environ.get("ROCKRL_SPAWNED") == "1"  # under torchrun the launcher owns the lifetime
    return DistContext(rank=rank, world_size=world, local_rank=local, backend=backend, owns_group=owns)


def shutdown(ctx: DistContext) -> None:
    if ctx.owns_group:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def _comm_device(ctx: DistContext) -> torch.device:
    return torch.device("cuda", torch.cuda.current_device()) if ctx.backend == "nccl" else torch.device("cpu")


def broadcast_parameters(ctx: DistContext, *modules: torch.nn.Module) -> None:
    """Rank 0's parameters and buffers into every rank (equal weights from the first step on)."""
    if not ctx.active:
        return
    import torch.distributed as dist

    with torch.no_grad():
        for module in modules:
            for t in [*module.parameters(), *module.buffers()]:
                dist.broadcast(t.data, src=0)


def make_grad_sync(ctx: DistContext):
    """``sync(params)``: gradients averaged over ranks in place (one flat all-reduce); None for K = 1.

    A parameter without a gradient on this rank counts as zero, so every rank reduces the same buffer."""
    if not ctx.active:
        return None
    import torch.distributed as dist

    def sync(params: list[torch.Tensor]) -> None:
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= ctx.world_size
        offset = 0
        for p, g in zip(params, grads):
            n = g.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone()
            offset += n

    return sync


def gather_objects(ctx: DistContext, obj) -> list:
    """Every rank's ``obj`` (picklable), in rank order; ``[obj]`` for K = 1."""
    if not ctx.active:
        return [obj]
    import torch.distributed as dist

    out = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(ctx: DistContext, obj):
    """Rank 0's ``obj`` on every rank."""
    if not ctx.active:
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_episodes(ctx: DistContext, episodes: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The episodes that ended on any rank in this rollout (per key, concatenated in rank order)."""
    if not ctx.active:
        return episodes
    merged: dict[str, list[np.ndarray]] = {}
    for eps in gather_objects(ctx, episodes):
        for k, v in eps.items():
            merged.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in merged.items()}


def sum_over_ranks(ctx: DistContext, value: int) -> int:
    if not ctx.active:
        return int(value)
    import torch.distributed as dist

    t = torch.tensor([float(value)], dtype=torch.float64, device=_comm_device(ctx))
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return int(round(float(t.item())))


def mean_over_ranks(ctx: DistContext, stats: dict[str, float]) -> dict[str, float]:
    """Each diagnostic averaged over ranks (the same keys on every rank: one PPO update each)."""
    if not ctx.active or not stats:
        return stats
    import torch.distributed as dist

    keys = sorted(stats)
    t = torch.tensor([float(stats[k]) for k in keys], dtype=torch.float64, device=_comm_device(ctx))
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    t /= ctx.world_size
    return {k: float(v) for k, v in zip(keys, t.tolist())}


def parameter_digest(*state_dicts: dict) -> str:
    """SHA-256 of the tensors of ``state_dicts`` (in order): equal digests = bit-identical weights."""
    h = hashlib.sha256()
    for sd in state_dicts:
        for name, t in sd.items():
            h.update(name.encode())
            h.update(t.detach().to("cpu").contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# --- spawning K ranks from one process ----------------------------------------------------------


def nproc_from(cfg) -> int:
    """distributed.nproc, or the number of visible CUDA devices."""
    nproc = cfg.distributed.get("nproc", None)
    if nproc is None:
        count = torch.cuda.device_count() if str(cfg.device) != "cpu" else 0
        require(count >= 1, "distributed.nproc", "no CUDA device visible; set the number of (gloo, CPU) "
                "processes, e.g. distributed.nproc=2 device=cpu")
        return count
    if str(cfg.device) != "cpu" and torch.cuda.is_available():
        require(int(nproc) <= torch.cuda.device_count(), "distributed.nproc",
                f"more processes than visible CUDA devices ({torch.cuda.device_count()})", int(nproc))
    return int(nproc)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(local_rank: int, world_size: int, port: int, train_fn, cfg_container: dict, run_dir: str, make_env,
            overrides: list, choices: dict, results) -> None:
    os.environ.update(RANK=str(local_rank), LOCAL_RANK=str(local_rank), WORLD_SIZE=str(world_size),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), ROCKRL_SPAWNED="1")
    from rockrl.config import from_container, user_errors_exit

    if str(cfg_container.get("device")) == "cpu":  # the ranks share the cores (torchrun sets OMP_NUM_THREADS=1)
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // world_size))

    with user_errors_exit():
        summary = train_fn(from_container(cfg_container), run_dir, make_env=make_env, overrides=overrides, choices=choices)
    if local_rank == 0:
        results.put(summary)


def launch(train_fn, cfg, run_dir, make_env=None, overrides=None, choices=None) -> dict:
    """Run ``train_fn`` (:func:`rockrl.train.train`, handed in: the learning layer does not import the entry points)
    on distributed.nproc spawned ranks; returns rank 0's summary."""
    import torch.multiprocessing as mp

    from rockrl.config import to_container

    nproc = nproc_from(cfg)
    port = int(cfg.distributed.master_port) if cfg.distributed.get("master_port") else free_port()
    ctx = mp.get_context("spawn")
    results = ctx.SimpleQueue()
    try:
        mp.start_processes(_worker, args=(nproc, port, train_fn, to_container(cfg), str(run_dir), make_env, list(overrides or []),
                                          dict(choices or {}), results), nprocs=nproc, join=True, start_method="spawn")
    except mp.ProcessExitedException as exc:  # a rank exited: 2 = a user error it printed, 130 = Ctrl-C
        raise SystemExit(exc.exit_code if exc.exit_code in (2, 130) else 1) from None
    except KeyboardInterrupt:  # the ranks got the SIGINT too: each saves (rank 0 the checkpoint) and exits
        raise SystemExit(130) from None
    return results.get() if not results.empty() else {}
