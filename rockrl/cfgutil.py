"""Reading config values that may come as a DictConfig, a dict, a dataclass/namespace or be absent."""

from __future__ import annotations


def cfg_get(cfg, key: str, default=None):
    """``cfg[key]``, or ``default`` when ``cfg`` is None, lacks ``key`` or holds None there."""
    if cfg is None:
        return default
    val = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    return default if val is None else val
