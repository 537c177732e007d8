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
