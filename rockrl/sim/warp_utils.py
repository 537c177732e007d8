"""Warp initialisation and device selection shared by every sim module."""

from __future__ import annotations

import os
import sys

import warp as wp

_initialised = False
_compile_noticed = False
# the Warp modules whose kernels a World (or a SoilDEM alone) launches
SIM_MODULES = ("rockrl.sim.dem", "rockrl.sim.excavator", "rockrl.sim.world")


def init_warp(quiet: bool = True) -> None:
    """Initialise Warp once (quiet by default: no banner, no per-module load lines; warnings still show)."""
    global _initialised
    if not _initialised:
        if hasattr(wp, "LOG_WARNING") and hasattr(wp.config, "log_level"):  # Warp >= 1.20
            wp.config.log_level = wp.LOG_WARNING if quiet else wp.LOG_INFO
        wp.config.quiet = quiet  # Warp < 1.20
        wp.init()
        _initialised = True


def _module_cached(name: str, device: str) -> bool:
    """Whether Warp's kernel cache holds a binary of module ``name`` (its current source) for ``device``."""
    cpu = str(device).startswith("cpu")
    ident = wp.get_module(name).get_module_identifier(block_dim=1 if cpu else None)  # CPU launches use block_dim 1
    folder = os.path.join(wp.config.kernel_cache_dir, ident)
    suffixes = (".o",) if cpu else (".cubin", ".ptx")
    return os.path.isdir(folder) and any(f.endswith(suffixes) for f in os.listdir(folder))


def compile_notice(device: str, modules=SIM_MODULES) -> bool:
    """One line on stderr, once per process, when the simulation's kernels are not yet compiled for ``device``
    (a fresh install, a new Warp or a changed kernel): the first launch then compiles them, silently, for about a
    minute. Returns whether it printed. Never fails: if Warp's cache layout is not the expected one, it says
    nothing."""
    global _compile_noticed
    if _compile_noticed:
        return False
    try:
        missing = [m for m in modules if m in sys.modules and not _module_cached(m, device)]
    except Exception:  # noqa: BLE001 - a private layout of Warp's; the notice is a courtesy
        return False
    if not missing:
        return False
    _compile_noticed = True
    print(f"rockrl: compiling simulation kernels for {device} on first use (about a minute; cached in "
          f"{wp.config.kernel_cache_dir})...", file=sys.stderr, flush=True)
    return True


def resolve_device(device: str = "auto") -> str:
    """Map ``auto`` to ``cuda:0`` when a CUDA device exists, else ``cpu``; validate explicit names."""
    init_warp()
    if device in (None, "", "auto"):
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    if device == "cuda":
        device = "cuda:0"
    try:
        wp.get_device(device)
    except Exception as exc:  # noqa: BLE001 - Warp raises several types here
        from rockrl.util.errors import ConfigError

        raise ConfigError(f"sim.device: unknown or unavailable device {device!r} ({exc})") from None
    return device


def cuda_available() -> bool:
    init_warp()
    return wp.get_cuda_device_count() > 0


def make_struct(struct, **fields):
    """An instance of the ``wp.struct`` ``struct`` with each of its fields given by keyword: a kernel argument built
    once from arrays that stay in place. A field left out (a null array in the kernel) or one the struct does not
    have is a TypeError here."""
    names = set(struct.vars)
    if set(fields) != names:
        raise TypeError(f"{getattr(struct, 'key', struct)}: fields missing {sorted(names - set(fields))}, "
                        f"unknown {sorted(set(fields) - names)}")
    out = struct()
    for name, value in fields.items():
        setattr(out, name, value)
    return out
