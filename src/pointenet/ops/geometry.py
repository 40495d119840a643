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


#: Cyclic Jacobi sweeps of :func:`sym3_eigh` (convergence is quadratic; 6 sweeps reach float64
#: round-off on every test case).
JACOBI_SWEEPS = 6


def sym3_eigh(m: torch.Tensor, sweeps: int = JACOBI_SWEEPS) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigen-decomposition of symmetric 3x3 matrices by cyclic Jacobi rotations.

    Plain tensor ops only (no LAPACK call), so it runs batched on any device and exports to
    ONNX and TorchScript; ``torch.linalg.eigh`` has no ONNX counterpart.

    Args:
        m: ``[..., 3, 3]`` symmetric matrices.

    Returns:
        ``(eigenvalues [..., 3] ascending, eigenvectors [..., 3, 3] as columns)``.
    """
    eye = torch.eye(3, dtype=m.dtype, device=m.device)
    a, v = m, eye.expand_as(m)
    for _ in range(sweeps):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            # the rotation that zeroes a[p, q]: t = tan(phi), |phi| <= pi/4 (no trig functions)
            apq = a[..., p, q]
            small = apq.abs() < 1e-30
            tau = (a[..., q, q] - a[..., p, p]) / (2 * torch.where(small, torch.ones_like(apq), apq))
            t = torch.where(tau >= 0, 1.0, -1.0).to(m.dtype) / (tau.abs() + torch.sqrt(tau * tau + 1))
            t = torch.where(small, torch.zeros_like(t), t)
            c = torch.rsqrt(t * t + 1)[..., None, None]
            s = t[..., None, None] * c
            diag = eye[p].outer(eye[p]) + eye[q].outer(eye[q])  # rotation in the (p, q) plane
            skew = eye[p].outer(eye[q]) - eye[q].outer(eye[p])
            rot = eye + (c - 1) * diag + s * skew
            a = rot.transpose(-1, -2) @ a @ rot
            v = v @ rot
    evals = (a * eye).sum(-1)  # the diagonal (torch.diagonal exports badly to ONNX for float64)
    evals, order = torch.topk(evals, 3, dim=-1, largest=False, sorted=True)
    return evals, v.gather(-1, order.unsqueeze(-2).expand_as(v))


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
    evals, evecs = sym3_eigh(cov)  # ascending eigenvalues
    normal = evecs[..., :, 0]
    pivot = normal.abs().argmax(-1, keepdim=True)
    normal = normal * (1 - 2 * (normal.gather(-1, pivot) < 0).to(normal.dtype))
    lam = evals.flip(-1).clamp_min(0.0) + eps
    curvature = lam / lam.sum(-1, keepdim=True)
    return normal.to(nbr_xyz.dtype), curvature.to(nbr_xyz.dtype)
