"""Neighbourhood grouping of PointNet++ set abstraction: radius-limited kNN (the nearest
neighbours, or neighbours spread over the ball) and relative offsets."""

from __future__ import annotations

import torch

from .gather import gather


def ball_query(d2: torch.Tensor, idx: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Radius-limited kNN grouping: of each centre's nearest neighbours (``d2, idx [B, S, >=k]``,
    ascending), the first ``k``, those farther than ``radius`` replaced by the nearest one (as
    ball query pads with its first hit). Returns ``[B, S, k]`` int64."""
    nbr = idx[..., :k]
    return torch.where(d2[..., :k] > radius * radius, nbr[..., :1], nbr)


def spread_ball_query(d2: torch.Tensor, idx: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """``k`` neighbours spread over the ball rather than its nearest: of each centre's ``P``
    nearest neighbours (``d2, idx [B, S, P]``, ascending, ``P >= k``), the ``c`` within ``radius``
    (at least the nearest one), those of ranks ``floor(j c / k)``, ``j = 0 .. k-1``.

    Where the ball holds more than ``k`` points, :func:`ball_query` keeps the ``k`` nearest (a
    patch around the centre: the 32 nearest points of a car's centre see one side of it); these
    ranks reach across the ball up to the ``P``-th neighbour, as CUDA ball query's first hits in
    index order do for shuffled points, but independent of the points' order. Where it holds at
    most ``k``, the same points as :func:`ball_query` (each at least once), so a max-pool over
    the group gives the same result. Returns ``[B, S, k]`` int64."""
    if d2.shape[-1] < k:
        raise ValueError(f"spread_ball_query needs at least k={k} neighbours per centre, got {d2.shape[-1]}")
    count = (d2 <= radius * radius).sum(-1, keepdim=True).clamp_min(1)              # [B, S, 1]
    rank = torch.arange(k, device=idx.device) * count // k                           # [B, S, k]
    return torch.gather(idx, -1, rank)


def group_points(xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor, nbr: torch.Tensor,
                 radius: float) -> torch.Tensor:
    """Each centre's neighbourhood: the neighbours' offsets from the centre divided by ``radius``,
    concatenated with their features.

    Shapes: ``xyz [B, N, 3]``, ``feat [B, N, C] | None``, ``centres [B, S, 3]``, ``nbr [B, S, k]``
    -> ``[B, S, k, 3 + C]``.
    """
    x = (gather(xyz, nbr) - centres.unsqueeze(2)) / radius
    return x if feat is None else torch.cat([x, gather(feat, nbr)], -1)
