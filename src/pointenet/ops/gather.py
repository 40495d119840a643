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
    B, N, C = x.shape
    if x.requires_grad and torch.is_grad_enabled():  # gather's backward is the faster one
        flat = idx.reshape(B, -1, 1).expand(-1, -1, C)
        return torch.gather(x, 1, flat).reshape(*idx.shape, C)
    rows = idx + torch.arange(B, device=idx.device).view(B, *[1] * (idx.dim() - 1)) * N
    return x.reshape(B * N, C).index_select(0, rows.reshape(-1)).reshape(*idx.shape, C)
