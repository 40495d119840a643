"""Canonical frames of regions of interest: origin at the box centre, x along its heading, z up."""

from __future__ import annotations

import math

import torch

from ...ops.angles import limit_period


def canonical_transform(points: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Points in each RoI's canonical frame: origin at the box centre, x along its heading, z up.

    ``local = R_z(-yaw) (p - centre)``. Shapes: ``points [..., P, 3+]``, ``rois [..., 7]`` ->
    ``[..., P, 3]``."""
    rel = points[..., :3] - rois[..., None, :3]
    c, s = torch.cos(rois[..., 6:7]), torch.sin(rois[..., 6:7])
    x, y = rel[..., 0] * c + rel[..., 1] * s, rel[..., 1] * c - rel[..., 0] * s
    return torch.stack([x, y, rel[..., 2]], -1)


def boxes_to_canonical(boxes: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Boxes ``[R, 7]`` expressed in the frames of ``rois [R, 7]`` (yaw relative, in [-pi, pi))."""
    centre = canonical_transform(boxes[:, None, :3], rois)[:, 0]
    return torch.cat([centre, boxes[:, 3:6], limit_period(boxes[:, 6:7] - rois[:, 6:7])], 1)


def boxes_from_canonical(local: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`boxes_to_canonical`: ``local [R, 7]`` in the frames of ``rois [R, 7]`` -> LiDAR."""
    c, s = torch.cos(rois[:, 6]), torch.sin(rois[:, 6])
    x = local[:, 0] * c - local[:, 1] * s + rois[:, 0]
    y = local[:, 0] * s + local[:, 1] * c + rois[:, 1]
    z = local[:, 2] + rois[:, 2]
    return torch.cat([torch.stack([x, y, z], 1), local[:, 3:6], limit_period(local[:, 6:7] + rois[:, 6:7])], 1)


def flip_heading(yaw: torch.Tensor) -> torch.Tensor:
    """Relative headings folded into [-pi/2, pi/2) (a box and its pi-rotation are the same box)."""
    return limit_period(yaw, 0.5, math.pi)


def canonical_anchors(rois: torch.Tensor) -> torch.Tensor:
    """Each RoI ``[R, 7]`` seen from its own canonical frame: centre 0 and yaw 0, its sizes kept."""
    return torch.cat([torch.zeros_like(rois[:, :3]), rois[:, 3:6], torch.zeros_like(rois[:, 6:])], 1)
