"""User-facing errors. Entry points catch these and print a single line (no traceback)."""


class RockRLError(Exception):
    """Base class for errors caused by user input (configs, files, checkpoints)."""


class ConfigError(RockRLError, ValueError):
    """A config value is invalid. The message names the key, e.g. ``material.friction: must be >= 0, got -1``."""


class AssetError(RockRLError, ValueError):
    """A mesh or other asset file is missing or broken. The message names the file."""


class CheckpointError(RockRLError, FileNotFoundError):
    """A checkpoint is missing or unreadable. The message names the file."""


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is a device allocation that failed: Warp's ``RuntimeError("Failed to allocate N bytes on
    device ...")`` or torch's ``OutOfMemoryError``. Not a bug but a size the device cannot hold (too many envs)."""
    if type(exc).__name__ == "OutOfMemoryError":
        return True
    return isinstance(exc, RuntimeError) and str(exc).startswith("Failed to allocate ")


def out_of_memory_message(exc: BaseException) -> str:
    """The one line for an allocation that failed (:func:`is_out_of_memory`), with the size in GB where Warp gave it."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    parts = text.split()
    if text.startswith("Failed to allocate ") and len(parts) > 3 and parts[3].isdigit():
        text = f"could not allocate {int(parts[3]) / 1e9:.1f} GB {' '.join(parts[5:])}".rstrip()
    return f"out of device memory ({text}): use fewer envs (sim.num_envs, num_envs) or a smaller problem"


def require(cond: bool, key: str, msg: str, value=None) -> None:
    """Raise ``ConfigError('key: msg, got value')`` unless ``cond`` holds."""
    if not cond:
        got = "" if value is None else f", got {value!r}"
        raise ConfigError(f"{key}: {msg}{got}")


def require_range(val, key: str, cast=float, minimum=None) -> tuple:
    """``(low, high)`` from a ``[low, high]`` config value; ConfigError naming ``key`` unless it is a pair with
    low <= high (and low >= ``minimum`` when given). The one rule for every range in the config."""
    ok = val is not None and not isinstance(val, (str, bytes)) and len(val) == 2
    rule = "low <= high" if minimum is None else f"{minimum} <= low <= high"
    require(ok, key, f"must be [low, high] with {rule}", val)
    lo, hi = cast(val[0]), cast(val[1])
    require(lo <= hi and (minimum is None or lo >= minimum), key, f"must be [low, high] with {rule}", list(val))
    return lo, hi
