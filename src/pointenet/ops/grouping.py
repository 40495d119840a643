"""Neighbourhood grouping of PointNet++ set abstraction: radius-limited kNN and relative offsets."""

from __future__ import annotations

import torch

from .gather import gather


def ball_query(d2: torch.Tensor, idx: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Radius-limited kNN grouping: of each centre's nearest neighbours (``d2, idx [B, S, >=k]``,
    ascending), the first ``k``, those farther than ``radius`` replaced by the nearest one (as
    ball query pads with its first hit). Returns ``[B, S, k]`` int64."""
    nbr = idx[..., :k]
    return torch.where(d2[..., :k] > radius * radius, nbr[..., :1], nbr)


def group_points(xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor, nbr: torch.Tensor,
                 radius: float) -> torch.Tensor:
    """Each centre's neighbourhood: the neighbours' offsets from the centre divided by ``radius``,
    concatenated with their features.

    Shapes: ``xyz [B, N, 3]``, ``feat [B, N, C] | None``, ``centres [B, S, 3]``, ``nbr [B, S, k]``
    -> ``[B, S, k, 3 + C]``.
    """
    x = (gather(xyz, nbr) - centres.unsqueeze(2)) / radius
    return x if feat is None else torch.cat([x, gather(feat, nbr)], -1)
