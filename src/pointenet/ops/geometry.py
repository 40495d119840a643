"""Local surface geometry: covariance, pseudo-normal and pseudo-curvature (PointeNet eqs. 5-6)."""

from __future__ import annotations

import torch


def local_covariance(nbr_xyz: torch.Tensor) -> torch.Tensor:
    """Covariance of each neighbourhood, eq. 5: ``M = 1/K sum_j p_j p_j^T - p_bar p_bar^T``.

    Computed in the centred form ``1/K sum_j (p_j - p_bar)(p_j - p_bar)^T`` (the same matrix,
    without the cancellation of the expanded form).

    Args:
        nbr_xyz: ``[..., K, 3]`` float neighbourhoods, e.g. ``[B, G, K, 3]``.

    Returns:
        ``[..., 3, 3]`` symmetric positive semi-definite matrices.
    """
    centred = nbr_xyz - nbr_xyz.mean(-2, keepdim=True)
    return centred.transpose(-1, -2) @ centred / nbr_xyz.shape[-2]


def normal_curvature(nbr_xyz: torch.Tensor, eps: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-normal and pseudo-curvature of each neighbourhood (eqs. 5-6).

    The pseudo-normal is the unit eigenvector of the smallest eigenvalue of the local covariance,
    its sign fixed so that its largest-magnitude component is positive (the eigen-solver's sign is
    arbitrary). The pseudo-curvature is the three eigenvalues ``c_1 >= c_2 >= c_3`` normalised to
    sum 1, with ``eps`` added to each so that degenerate neighbourhoods (all points equal) give
    ``(1/3, 1/3, 1/3)``. Duplicate, collinear and coplanar neighbourhoods give finite outputs.
    No gradient flows through this op (geometry is non-learnable).

    Args:
        nbr_xyz: ``[..., K, 3]`` float neighbourhoods, ``K >= 1``.
        eps: added to each eigenvalue before normalising.

    Returns:
        ``(normal, curvature)``: ``[..., 3]`` unit vectors and ``[..., 3]`` non-negative vectors
        summing to 1 (descending), both in the dtype of ``nbr_xyz``.
    """
    cov = local_covariance(nbr_xyz.detach().to(torch.float64))
    evals, evecs = torch.linalg.eigh(cov)  # ascending eigenvalues
    normal = evecs[..., :, 0]
    pivot = normal.abs().argmax(-1, keepdim=True)
    normal = normal * torch.where(normal.gather(-1, pivot) < 0, -1.0, 1.0)
    lam = evals.flip(-1).clamp_min(0.0) + eps
    curvature = lam / lam.sum(-1, keepdim=True)
    return normal.to(nbr_xyz.dtype), curvature.to(nbr_xyz.dtype)
