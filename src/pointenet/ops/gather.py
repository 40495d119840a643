"""Gathering of points or features by per-batch index."""

from __future__ import annotations

import torch


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Pick rows of ``x`` per batch element.

    Args:
        x: ``[B, N, C]`` points or features (any dtype).
        idx: ``[B, *S]`` int64 indices into ``N`` (any number of trailing dims, e.g. ``[B, G]`` or
            ``[B, G, K]``).

    Returns:
        ``[B, *S, C]`` with ``out[b, s..., :] = x[b, idx[b, s...], :]``.
    """
    if x.dim() != 3:
        raise ValueError(f"gather expects x of shape [B, N, C], got {list(x.shape)}")
    if idx.shape[0] != x.shape[0]:
        raise ValueError(f"batch sizes differ: x has {x.shape[0]}, idx has {idx.shape[0]}")
    B, _, C = x.shape
    flat = idx.reshape(B, -1, 1).expand(-1, -1, C)
    return torch.gather(x, 1, flat).reshape(*idx.shape, C)
