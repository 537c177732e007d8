"""Small torch helpers shared by the env and its sim-to-real features."""
from __future__ import annotations

import torch


def assign_rows_(dst: torch.Tensor, mask: torch.Tensor, src) -> torch.Tensor:
    """``dst[mask] = src[mask]`` in place (``src``: a tensor of dst's shape, or a scalar), for a boolean ``mask`` over
    dst's first dim, without the host sync of boolean indexing on CUDA (it counts the rows first): the env resets
    some rows at nearly every step of a batched rollout."""
    rows = mask.reshape(mask.shape[0], *([1] * (dst.dim() - 1)))
    if isinstance(src, torch.Tensor):
        return dst.copy_(torch.where(rows, src.to(dst.dtype), dst))
    return dst.masked_fill_(rows, src)
