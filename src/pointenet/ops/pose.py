"""Trigonometric positional encoding PosE (Point-NN; PointeNet eq. 4)."""

from __future__ import annotations

import torch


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
    D = x.shape[-1]
    if out_dim % (2 * D) != 0:
        raise ValueError(f"PosE out_dim ({out_dim}) must be a multiple of 2 x input dims ({2 * D})")
    F = out_dim // (2 * D)
    inv_freq = beta / alpha ** (torch.arange(F, device=x.device, dtype=x.dtype) / F)
    angle = x.unsqueeze(-1) * inv_freq  # [..., D, F]
    if (torch.is_grad_enabled() and x.requires_grad) or torch.jit.is_tracing():
        return torch.cat([angle.sin(), angle.cos()], -1).flatten(-2)
    out = x.new_empty(*x.shape, 2 * F)
    torch.sin(angle, out=out[..., :F])
    torch.cos(angle, out=out[..., F:])
    return out.flatten(-2)
