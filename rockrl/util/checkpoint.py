"""Training checkpoints: one file, written atomically, loadable for resume and evaluation.

A checkpoint is a dict: ``policy`` and ``value`` (state dicts), ``optimizer``, ``frames`` (env steps
collected), ``iteration``, ``rng`` (torch, cuda, numpy, python states), ``episode_window`` (rolling
training statistics), ``config`` (the resolved config as a plain dict; ``load_checkpoint`` merges it onto the composed
defaults, so a checkpoint written before an option existed reads as if it held the option's default) and ``format``
(version).
Multi-GPU runs add ``world_size``, ``rng_ranks`` (every rank's RNG states, rank order) and
``rank_param_digests`` (every rank's weight digest, rockrl.learn.distributed.parameter_digest: all equal).
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from rockrl.util.errors import CheckpointError

FORMAT = 1
REQUIRED = ("policy", "value", "optimizer", "frames", "iteration", "rng", "config")


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` to ``path`` atomically: a temp file in the same dir, fsync, then os.replace,
    so a kill mid-write leaves the previous checkpoint intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save({"format": FORMAT, **state}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """Load a checkpoint written by ``save_checkpoint``; CheckpointError naming the file otherwise.

    ``weights_only=False`` because the file holds numpy/python RNG states: load only your own files.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "last.pt"
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for corrupt files
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {(str(exc).splitlines() or [''])[0]})") from None
    missing = [k for k in REQUIRED if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a rockrl checkpoint (missing {', '.join(missing)})")
    from rockrl.config import upgrade_saved

    state["config"] = upgrade_saved(state["config"])
    return state
