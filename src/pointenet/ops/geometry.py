"""Local surface geometry: covariance, pseudo-normal and pseudo-curvature (PointeNet eqs. 5-6)."""

from __future__ import annotations

import torch

from ._checks import tracing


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


#: Most cyclic Jacobi sweeps of :func:`sym3_eigh` (convergence is quadratic; 6 sweeps reach
#: float64 round-off on every test case, 4 on ModelNet neighbourhoods).
JACOBI_SWEEPS = 6
#: :func:`sym3_eigh` stops early once every off-diagonal entry is below this fraction of the
#: matrix's diagonal magnitude ``|A_00| + |A_11| + |A_22|``: the rotations left would move the
#: eigenvalues by less than float64 round-off.
JACOBI_TOL = 1e-18


def _converged(d: list, o: list, zero: torch.Tensor) -> bool:
    """Whether every off-diagonal entry of every matrix is below :data:`JACOBI_TOL` of its
    diagonal magnitude."""
    live = [x.abs() for x in o if x is not zero]
    if not live:
        return True
    scale = (d[0].abs() + d[1].abs() + d[2].abs()).mul_(JACOBI_TOL)
    return bool((torch.stack(live).amax(0) <= scale).all())


def sym3_eigh(m: torch.Tensor, sweeps: int = JACOBI_SWEEPS) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigen-decomposition of symmetric 3x3 matrices by cyclic Jacobi rotations.

    Plain tensor ops only (no LAPACK call), so it runs batched on any device and exports to
    ONNX and TorchScript; ``torch.linalg.eigh`` has no ONNX counterpart.

    Structure of arrays: the six unique entries of ``A`` (diagonal ``d[i] = A_ii``, off-diagonal
    ``o[r] = A_pq`` with ``{p, q, r} = {0, 1, 2}``) are separate ``[...]`` tensors and the
    eigenvector columns ``v[j]`` separate ``[3, ...]`` tensors, so a rotation is a few dozen
    elementwise ops instead of batched 3x3 matmuls. The rotation in the ``(p, q)`` plane with
    ``t = tan(phi) = sign(tau) / (|tau| + sqrt(tau^2 + 1))``, ``tau = (A_qq - A_pp) / (2 A_pq)``
    (``|phi| <= pi/4``; no rotation where ``|A_pq| < 1e-30``), ``c = cos(phi)``, ``s = sin(phi)``,
    zeroes ``A_pq`` by the classic update::

        A_pp -= t A_pq,   A_qq += t A_pq,   A_pq = 0,
        (A_rp, A_rq) <- (c A_rp - s A_rq,  s A_rp + c A_rq),
        (v_p, v_q)   <- (c v_p - s v_q,  s v_p + c v_q).

    From the fourth sweep on, it stops as soon as the off-diagonal is negligible everywhere
    (:data:`JACOBI_TOL`), so most batches take four sweeps instead of ``sweeps``.

    Args:
        m: ``[..., 3, 3]`` symmetric matrices (only the upper triangle is read).
        sweeps: the most sweeps to run.

    Returns:
        ``(eigenvalues [..., 3] ascending, eigenvectors [..., 3, 3] as columns)``.
    """
    d = [m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]]  # indexing: torch.diagonal exports badly to ONNX (float64)
    o = [m[..., 1, 2], m[..., 0, 2], m[..., 0, 1]]
    one, zero = torch.ones_like(d[0]), torch.zeros_like(d[0])
    v = [torch.stack([one if i == j else zero for i in range(3)]) for j in range(3)]  # identity
    adaptive = not tracing()  # traced or exported graphs keep the fixed sweep count
    for sweep in range(sweeps):
        if adaptive and sweep >= 3 and _converged(d, o, zero):
            break
        for p, q, r in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
            apq = o[r]
            small = apq.abs() < 1e-30
            tau = (d[q] - d[p]) / (2 * torch.where(small, one, apq))
            sgn = (torch.sign(tau) + 0.5).sign()  # sign with sign(0) = 1; faster than torch.where
            t = torch.where(small, zero, sgn / (tau.abs() + torch.sqrt(tau * tau + 1)))
            c = torch.rsqrt(t * t + 1)
            s = t * c
            d[p], d[q], o[r] = d[p] - t * apq, d[q] + t * apq, zero
            # (A_rp, A_rq) = (o[q], o[p]); after the first rotation one of them is the exact zero
            # left by the previous one: skip its products (same result, fewer ops)
            if o[p] is zero:
                o[q], o[p] = c * o[q], s * o[q]
            elif o[q] is zero:
                o[q], o[p] = -s * o[p], c * o[p]
            else:
                o[q], o[p] = c * o[q] - s * o[p], s * o[q] + c * o[p]
            v[p], v[q] = c * v[p] - s * v[q], s * v[p] + c * v[q]
    evals, order = torch.topk(torch.stack(d, -1), 3, dim=-1, largest=False, sorted=True)
    vecs = torch.stack(v, -1).movedim(0, -2)  # [..., 3, 3], v[j] in column j
    return evals, vecs.gather(-1, order.unsqueeze(-2).expand_as(vecs))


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
