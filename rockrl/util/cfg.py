"""Reading config values that may come as a DictConfig, a dict, a dataclass/namespace or be absent."""

from __future__ import annotations


def with_num_envs(cfg, num_envs: int):
    """A resolved copy of ``cfg`` with sim.num_envs = ``num_envs`` (an env of its own: demonstrations, validation)."""
    from omegaconf import OmegaConf, open_dict

    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    with open_dict(out):
        out.sim.num_envs = int(num_envs)
    return out


def cfg_get(cfg, key: str, default=None):
    """``cfg[key]``, or ``default`` when ``cfg`` is None, lacks ``key`` or holds None there."""
    if cfg is None:
        return default
    val = cfg.get(key, default) if hasattr(cfg, "get") else getattr(cfg, key, default)
    return default if val is None else val
