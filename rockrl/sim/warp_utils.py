"""Warp initialisation and device selection shared by every sim module."""

from __future__ import annotations

import warp as wp

_initialised = False


def init_warp(quiet: bool = True) -> None:
    """Initialise Warp once (quiet by default so kernels' cache messages do not flood logs)."""
    global _initialised
    if not _initialised:
        wp.config.quiet = quiet
        wp.init()
        _initialised = True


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
