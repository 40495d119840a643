"""Point cloud transforms: normalisation, resampling, and the paper's training augmentations."""

from __future__ import annotations

import numpy as np
import torch


def normalize_unit_sphere(points: np.ndarray) -> np.ndarray:
    """Centre the xyz columns of ``[N, C]`` points at the origin and scale them into the unit sphere.

    Extra columns (normals) are left as they are. Returns a new float32 ``[N, C]`` array.
    """
    out = np.array(points, dtype=np.float32, copy=True)
    xyz = out[:, :3] - out[:, :3].mean(0)
    scale = np.linalg.norm(xyz, axis=1).max()
    out[:, :3] = xyz / scale if scale > 0 else xyz
    return out


def resample(points: np.ndarray, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Return exactly ``n`` rows of ``[N, C]`` points.

    With ``rng`` None the first ``n`` rows are kept (files such as ModelNet's are already in random
    order) or, for fewer than ``n`` points, rows are repeated cyclically; with ``rng`` a random
    subset (without replacement when ``N >= n``).
    """
    N = points.shape[0]
    if N == 0:
        raise ValueError("cannot resample an empty point cloud")
    if rng is None:
        return points[np.arange(n) % N]
    idx = rng.choice(N, n, replace=N < n)
    return points[idx]


def scale_translate(points: torch.Tensor, generator: torch.Generator | None = None,
                    scale_range: tuple[float, float] = (2 / 3, 3 / 2),
                    translate_range: float = 0.2) -> torch.Tensor:
    """Random anisotropic scaling and translation of the xyz columns, per cloud and axis.

    Args: points ``[B, N, C]``; the scale of each axis is uniform in ``scale_range``, the shift
    uniform in ``[-translate_range, translate_range]``. Returns a new ``[B, N, C]`` tensor.
    """
    B = points.shape[0]
    lo, hi = scale_range
    s = torch.rand(B, 1, 3, generator=generator) * (hi - lo) + lo
    t = (torch.rand(B, 1, 3, generator=generator) * 2 - 1) * translate_range
    out = points.clone()
    out[..., :3] = points[..., :3] * s.to(points) + t.to(points)
    return out


def shuffle_points(points: torch.Tensor, generator: torch.Generator | None = None,
                   *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Permute the point order of ``[B, N, ...]`` tensors with one random permutation per batch."""
    perm = torch.rand(points.shape[:2], generator=generator).argsort(1).to(points.device)
    return tuple(torch.gather(t, 1, perm.view(*perm.shape, *[1] * (t.dim() - 2)).expand_as(t))
                 for t in (points, *others))


def augment(points: torch.Tensor, train_cfg: dict, generator: torch.Generator | None = None,
            *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The training augmentations listed in ``train_cfg['augment']``, in order: ``scale_translate``
    (xyz of ``points [B, N, C]``) and ``shuffle`` (the same point permutation applied to every
    tensor in ``others``, e.g. per-point labels ``[B, N]``). Returns ``(points, *others)``."""
    for name in train_cfg.get("augment", []):
        if name == "scale_translate":
            points = scale_translate(points, generator, tuple(train_cfg.get("scale_range", (2 / 3, 3 / 2))),
                                     float(train_cfg.get("translate_range", 0.2)))
        elif name == "shuffle":
            points, *others = shuffle_points(points, generator, *others)
        else:
            raise ValueError(f"unknown augmentation {name!r}; choose from scale_translate, shuffle")
    return (points, *others)
