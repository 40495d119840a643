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


def rotate_z(points: torch.Tensor, generator: torch.Generator | None = None,
             max_degrees: float = 180.0) -> torch.Tensor:
    """Random rotation of xyz (and normals, columns 3:6 when present) about the up axis ``z``, one
    angle per cloud uniform in ``[-max_degrees, max_degrees]``. ``[B, N, C]`` -> new ``[B, N, C]``."""
    B = points.shape[0]
    theta = (torch.rand(B, generator=generator) * 2 - 1) * (max_degrees * torch.pi / 180)
    c, s = theta.cos(), theta.sin()
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rot = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).view(B, 3, 3).to(points)
    out = points.clone()
    for lo in (0, 3) if points.shape[-1] >= 6 else (0,):
        out[..., lo:lo + 3] = points[..., lo:lo + 3] @ rot.transpose(1, 2)
    return out


def jitter(points: torch.Tensor, generator: torch.Generator | None = None, sigma: float = 0.01,
           clip: float = 0.05) -> torch.Tensor:
    """Gaussian noise of standard deviation ``sigma``, clipped at ``clip``, added to the xyz of every
    point (PointNet's jitter). ``[B, N, C]`` -> new ``[B, N, C]``."""
    noise = (torch.randn(points.shape[:2] + (3,), generator=generator) * sigma).clamp(-clip, clip)
    out = points.clone()
    out[..., :3] += noise.to(out)
    return out


def shuffle_points(points: torch.Tensor, generator: torch.Generator | None = None,
                   *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Permute the point order of ``[B, N, ...]`` tensors with one random permutation per batch."""
    perm = torch.rand(points.shape[:2], generator=generator).argsort(1).to(points.device)
    return tuple(torch.gather(t, 1, perm.view(*perm.shape, *[1] * (t.dim() - 2)).expand_as(t))
                 for t in (points, *others))


def augment(points: torch.Tensor, train_cfg: dict, generator: torch.Generator | None = None,
            *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The training augmentations listed in ``train_cfg['augment']``, in their order:
    ``scale_translate``, ``rotate_z`` and ``jitter`` (xyz of ``points [B, N, C]``) and ``shuffle``
    (the same point permutation applied to every tensor in ``others``, e.g. per-point labels
    ``[B, N]``). Returns ``(points, *others)``."""
    for name in train_cfg.get("augment", []):
        if name == "scale_translate":
            points = scale_translate(points, generator, tuple(train_cfg.get("scale_range", (2 / 3, 3 / 2))),
                                     float(train_cfg.get("translate_range", 0.2)))
        elif name == "rotate_z":
            points = rotate_z(points, generator, float(train_cfg.get("rotate_degrees", 180.0)))
        elif name == "jitter":
            points = jitter(points, generator, float(train_cfg.get("jitter_sigma", 0.01)),
                            float(train_cfg.get("jitter_clip", 0.05)))
        elif name == "shuffle":
            points, *others = shuffle_points(points, generator, *others)
        else:
            raise ValueError(f"unknown augmentation {name!r}; choose from scale_translate, rotate_z, jitter, shuffle")
    return (points, *others)


PERTURBATIONS = ("resample", "density", "scale", "rotate", "jitter")


def perturb_points(points: torch.Tensor, kinds: tuple[str, ...] | list[str], n_points: int,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """The validation protocol's shifts of a shape, one random draw per cloud: ``[B, N, C]`` ->
    ``[B, n, C]`` with ``n = min(n_points, N)``; the kinds apply in the order of
    :data:`PERTURBATIONS`, whatever the order given.

    - ``resample``: a uniformly random subset of ``n`` of the ``N`` points (another sampling of the
      surface than the file's first ``n`` points; needs ``N > n`` to change anything);
    - ``density``: a subset of ``n`` drawn with weights ``0.1 + 0.9 sigmoid(4 <x, u>)`` for a random
      direction ``u``: one side of the shape sampled up to 10x more densely than the other;
    - ``scale``: anisotropic scaling uniform in ``[0.8, 1.25]`` per axis;
    - ``rotate``: rotation about the up axis z, uniform in ``[-15, 15]`` degrees;
    - ``jitter``: Gaussian noise of standard deviation 0.01 clipped at 0.03 on xyz.

    Without ``resample`` or ``density`` the first ``n`` points are kept.
    """
    unknown = set(kinds) - set(PERTURBATIONS)
    if unknown:
        raise ValueError(f"unknown perturbation(s) {sorted(unknown)}; choose from {', '.join(PERTURBATIONS)}")
    B, N, C = points.shape
    n = min(n_points, N)
    if "density" in kinds:
        u = torch.nn.functional.normalize(torch.randn(B, 1, 3, generator=generator), dim=-1).to(points)
        w = 0.1 + 0.9 * torch.sigmoid(4 * (points[..., :3] * u).sum(-1))
        idx = torch.stack([torch.multinomial(w[b].cpu(), n, generator=generator) for b in range(B)])
    elif "resample" in kinds:
        idx = torch.rand(B, N, generator=generator).argsort(1)[:, :n]
    else:
        idx = torch.arange(n).expand(B, n)
    out = torch.gather(points, 1, idx.to(points.device).unsqueeze(-1).expand(-1, -1, C))
    if "scale" in kinds:
        out = scale_translate(out, generator, (0.8, 1.25), 0.0)
    if "rotate" in kinds:
        out = rotate_z(out, generator, 15.0)
    if "jitter" in kinds:
        out = jitter(out, generator, 0.01, 0.03)
    return out
