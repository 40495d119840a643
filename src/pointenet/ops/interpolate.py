"""Inverse-distance interpolation over the three nearest neighbours (feature propagation)."""

from __future__ import annotations

import torch

from .gather import gather
from .knn import knn


def three_nn_interpolate(xyz: torch.Tensor, src_xyz: torch.Tensor, src_feat: torch.Tensor,
                         eps: float = 1e-8) -> torch.Tensor:
    """Carry features from a sparse set of points to a dense one (PointNet++ decoder).

    Each dense point gets the average of its 3 nearest sparse points' features weighted by
    ``1 / (d^2 + eps)``, normalised to sum 1; with fewer than 3 sparse points, all are used.

    Args:
        xyz: ``[B, N, 3]`` dense points; src_xyz: ``[B, S, 3]`` sparse points.
        src_feat: ``[B, S, C]`` features of the sparse points.

    Returns:
        ``[B, N, C]`` interpolated features (exact where a dense point coincides with a sparse one,
        up to ``eps``).
    """
    if src_feat.shape[:2] != src_xyz.shape[:2]:
        raise ValueError(f"src_feat {list(src_feat.shape)} does not match src_xyz {list(src_xyz.shape)}")
    S = src_xyz.shape[1]
    if S == 1:
        return src_feat.expand(-1, xyz.shape[1], -1)
    d2, idx = knn(xyz, src_xyz, min(3, S))
    w = 1.0 / (d2 + eps)
    w = w / w.sum(-1, keepdim=True)
    return (gather(src_feat, idx) * w.unsqueeze(-1)).sum(-2)
