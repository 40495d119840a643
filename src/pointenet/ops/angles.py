"""Angle wrapping (headings of boxes, relative yaws)."""

from __future__ import annotations

import math

import torch


def limit_period(angle, offset: float = 0.5, period: float = 2 * math.pi):
    """Wrap angles into ``[-offset * period, (1 - offset) * period)``.

    Args:
        angle: tensor of any shape (or a Python float) in radians.
        offset: ``0.5`` gives ``[-period/2, period/2)``, ``0`` gives ``[0, period)``.
        period: the period, ``2*pi`` by default.

    Returns:
        same shape and dtype as ``angle``.
    """
    if isinstance(angle, torch.Tensor):
        return angle - torch.floor(angle / period + offset) * period
    return angle - math.floor(angle / period + offset) * period
