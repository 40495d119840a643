"""Trigonometric positional encoding PosE (Point-NN; PointeNet eq. 4)."""

from __future__ import annotations

import torch

from ._checks import tracing


def _frequencies(out_dim: int, D: int) -> int:
    if out_dim % (2 * D) != 0:
        raise ValueError(f"PosE out_dim ({out_dim}) must be a multiple of 2 x input dims ({2 * D})")
    return out_dim // (2 * D)


def _inv_freq(F: int, alpha: float, beta: float, device, dtype=torch.float64) -> torch.Tensor:
    """``beta / alpha^(m / F)`` for ``m`` in ``[0, F)``."""
    return beta / alpha ** (torch.arange(F, device=device, dtype=dtype) / F)


def pose(x: torch.Tensor, out_dim: int, alpha: float = 1000.0, beta: float = 100.0) -> torch.Tensor:
    """Encode each of the ``D`` input coordinates with ``out_dim / D`` sines and cosines.

    For coordinate ``x_d`` and frequency index ``m`` in ``[0, F)`` with ``F = out_dim / (2 D)``:
    ``sin(beta x_d / alpha^(m/F))`` and ``cos(beta x_d / alpha^(m/F))``. Channel ``d * 2F + m``
    holds the sine, channel ``d * 2F + F + m`` the cosine (the layout of Point-NN's PosE).

    Args:
        x: ``[..., D]`` float (e.g. normalised neighbour offsets, ``D = 3``).
        out_dim: output channels, a multiple of ``2 D``.
        alpha: wavelength base; beta: input scale.

    Returns:
        ``[..., out_dim]`` float, same dtype as ``x``.
    """
    F = _frequencies(out_dim, x.shape[-1])
    angle = x.unsqueeze(-1) * _inv_freq(F, alpha, beta, x.device, x.dtype)  # [..., D, F]
    if (torch.is_grad_enabled() and x.requires_grad) or tracing():
        return torch.cat([angle.sin(), angle.cos()], -1).flatten(-2)
    out = x.new_empty(*x.shape, 2 * F)
    torch.sin(angle, out=out[..., :F])
    torch.cos(angle, out=out[..., F:])
    return out.flatten(-2)


def pose_table(x: torch.Tensor, out_dim: int, alpha: float = 1000.0, beta: float = 100.0,
               dtype: torch.dtype | None = None) -> torch.Tensor:
    """``pose(x)`` beside its sine/cosine-swapped copy, for :func:`pose_difference`.

    Computed in float64 (the angles of absolute coordinates are larger than those of offsets, so
    float32 sines would lose digits) and returned in ``dtype`` (default: ``x``'s).

    Shapes: ``[..., 3] -> [..., 2 * out_dim]``: ``pose(x)``, then the same with each coordinate's
    sines and cosines exchanged.
    """
    D = x.shape[-1]
    F = _frequencies(out_dim, D)
    angle = x.detach().to(torch.float64).unsqueeze(-1) * _inv_freq(F, alpha, beta, x.device)
    sin, cos = angle.sin(), angle.cos()
    if tracing():  # stacked, not written into slices (which export as slow ScatterND nodes)
        sin, cos = sin.to(dtype or x.dtype), cos.to(dtype or x.dtype)
        return torch.stack([torch.stack([sin, cos], -2), torch.stack([cos, sin], -2)], -4).flatten(-4)
    out = x.new_empty(*x.shape[:-1], 2, D, 2, F, dtype=dtype or x.dtype)  # [..., pose | swapped, coordinate, sin | cos, F]
    out[..., 0, :, 0, :], out[..., 0, :, 1, :] = sin, cos
    out[..., 1, :, 0, :], out[..., 1, :, 1, :] = cos, sin
    return out.flatten(-4)


def pose_factors(t_ctr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-centre factors of :func:`pose_difference`: ``[cos_c, cos_c]`` and ``[-sin_c, sin_c]``
    per coordinate. Shapes: ``[..., 2D] -> ([..., D], [..., D])``."""
    ctr = t_ctr.unflatten(-1, (2, 3, 2, -1))  # [..., pose | swapped, coordinate, sin | cos, F]
    cos_c, sin_c = ctr[..., 1, :, :1, :], ctr[..., 0, :, :1, :]
    return torch.cat([cos_c, cos_c], -2).flatten(-3), torch.cat([-sin_c, sin_c], -2).flatten(-3)


def pose_difference(t_nbr: torch.Tensor | tuple[torch.Tensor, torch.Tensor],
                    t_ctr: torch.Tensor | tuple[torch.Tensor, torch.Tensor],
                    out: torch.Tensor | None = None) -> torch.Tensor:
    """PosE of a difference ``x_j - x_c`` from the tables of each term, by angle addition.

    ``sin(a - b) = sin a cos b - cos a sin b`` and ``cos(a - b) = cos a cos b + sin a sin b``: with
    :func:`pose_table` computed once per point, the encoding of every neighbour offset costs two
    multiply-adds per channel instead of a sine or cosine (the table's own trigonometry runs over
    ``N`` points, not ``G x K`` neighbours). Same layout as :func:`pose`.

    Args:
        t_nbr: ``[..., K, 2D]`` tables of the neighbours (``pose_table(x_j)``), or its two halves
            ``[..., K, D]`` each (gathered apart).
        t_ctr: ``[..., 1, 2D]`` (or broadcastable) tables of the centres (``pose_table(x_c)``), or
            their :func:`pose_factors` computed beforehand.
        out: optional ``[..., K, D]`` buffer to write into (no gradients then).

    Returns:
        ``[..., K, D]`` equal to ``pose(x_j - x_c)`` up to the rounding of the tables.
    """
    a, b = t_ctr if isinstance(t_ctr, tuple) else pose_factors(t_ctr)
    if isinstance(t_nbr, tuple):
        first, second = t_nbr
    else:
        D = t_nbr.shape[-1] // 2
        first, second = t_nbr[..., :D], t_nbr[..., D:]
    if out is None:
        return first * a + second * b
    return torch.mul(first, a, out=out).addcmul_(second, b)
