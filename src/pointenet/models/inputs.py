"""Per-point input features of the networks, computed from the points tensor."""

from __future__ import annotations

import torch

from ..ops._checks import check_points

FEATURES = {"xyz": 3, "normal": 3, "height": 1}


def feature_channels(features: list[str]) -> int:
    """Number of channels of the listed input features."""
    unknown = [f for f in features if f not in FEATURES]
    if unknown:
        raise ValueError(f"unknown input feature(s) {unknown}; choose from {list(FEATURES)}")
    return sum(FEATURES[f] for f in features)


def input_features(points: torch.Tensor, features: list[str], gravity_axis: int = 1) -> torch.Tensor:
    """Assemble the network input from ``points [B, N, 3 (+3 normals)]``.

    ``xyz``: coordinates; ``normal``: columns 3:6; ``height``: height above the lowest point of the
    cloud along ``gravity_axis`` (ScanObjectNN recipe, y axis). Returns ``[B, N, C]``.
    """
    parts = []
    for f in features:
        if f == "xyz":
            parts.append(points[..., :3])
        elif f == "normal":
            if points.shape[-1] < 6:
                raise ValueError(f"the model expects normals: points must be [B, N, 6], got {list(points.shape)} "
                                 "(.npy / headerless text files: data.columns=xyz+normals)")
            parts.append(points[..., 3:6])
        else:
            h = points[..., gravity_axis:gravity_axis + 1]
            parts.append(h - h.amin(1, keepdim=True))
    return torch.cat(parts, -1)


def check_input(points: torch.Tensor, min_points: int) -> None:
    """Clear errors for wrong shapes, non-finite values and too few points."""
    check_points(points, "points", 3, at_least=True)
    if points.shape[1] < min_points:
        raise ValueError(f"too few points: the model needs at least {min_points} per cloud, "
                         f"got {points.shape[1]}")
