"""User-facing errors. Entry points catch these and print a single line (no traceback)."""


class RockRLError(Exception):
    """Base class for errors caused by user input (configs, files, checkpoints)."""


class ConfigError(RockRLError, ValueError):
    """A config value is invalid. The message names the key, e.g. ``material.friction: must be >= 0, got -1``."""


class AssetError(RockRLError, ValueError):
    """A mesh or other asset file is missing or broken. The message names the file."""


class CheckpointError(RockRLError, FileNotFoundError):
    """A checkpoint is missing or unreadable. The message names the file."""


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
