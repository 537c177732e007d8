"""Config helpers shared by the layers."""

from __future__ import annotations


def with_num_envs(cfg, num_envs: int):
    """A resolved copy of ``cfg`` with sim.num_envs = ``num_envs`` (an env of its own: demonstrations, validation)."""
    from omegaconf import OmegaConf, open_dict

    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    with open_dict(out):
        out.sim.num_envs = int(num_envs)
    return out
