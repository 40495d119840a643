"""Procedurally generated shape-classification data (the embedded default data set).

Every sample is generated on the fly from a deterministic random stream derived from
``(seed, split, index)``, so ``pointenet train`` works without downloading anything and
the data are identical across runs and machines (same numpy version).

Pipeline of :func:`make_sample`:

1. ``sample_shape``: points uniformly distributed (area-weighted) on the surface of a
   canonical shape of roughly unit size (it fits in a ball of radius about 1).
2. Mild anisotropic scaling, one factor per axis drawn log-uniformly from [0.8, 1.25].
3. A uniformly random rotation in SO(3) (all classes; no canonical "up" survives).
4. A random global scale drawn uniformly from [0.6, 1.4].
5. With probability 0.3, partial occlusion: the points on one side of a random plane are
   dropped (the plane removes between 5 % and 25 % of the points) and the survivors are
   re-sampled with replacement back to ``n_points``.
6. Isotropic Gaussian noise with sigma 0.01 (in canonical units, i.e. added after the
   global scale, so its relative strength varies with the scale).
7. Centring at the centroid and scaling so that the largest point norm is exactly 1.

Only numpy is used for generation; torch is needed for :class:`SyntheticShapes`.
"""

from __future__ import annotations

import operator
from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

__all__ = [
    "SHAPE_CLASSES",
    "SPLITS",
    "DEFAULT_PER_CLASS",
    "sample_shape",
    "make_sample",
    "SyntheticShapes",
]

# ---------------------------------------------------------------------------------- constants
SPHERE_RADIUS = 1.0
CUBE_HALF = 0.6
CYLINDER_RADIUS = 0.5
CYLINDER_HALF_HEIGHT = 0.7
TORUS_MAJOR = 0.7
TORUS_MINOR = 0.25

SPLITS: dict[str, int] = {"train": 0, "val": 1, "test": 2}
"""Allowed split names and the integer id mixed into the random seed."""

DEFAULT_PER_CLASS: dict[str, int] = {"train": 100, "val": 20, "test": 40}
"""Default number of samples per class for each split."""

SCALE_RANGE = (0.6, 1.4)
ANISO_RANGE = (0.8, 1.25)
NOISE_SIGMA = 0.01
OCCLUSION_PROB = 0.3
OCCLUSION_FRACTION = (0.05, 0.25)

Sampler = Callable[[int, np.random.Generator], np.ndarray]
Part = tuple[float, Sampler]

# ------------------------------------------------------------------------- surface primitives


def _sample_parts(parts: Sequence[Part], n: int, rng: np.random.Generator) -> np.ndarray:
    """Sample ``n`` points from a union of surface parts, weighting each by its area.

    ``parts`` is a sequence of ``(area, sampler)``; ``sampler(k, rng)`` returns ``[k, 3]``
    float64 points. Returns ``[n, 3]`` float64 points in random order.
    """
    areas = np.array([a for a, _ in parts], dtype=np.float64)
    counts = rng.multinomial(n, areas / areas.sum())
    chunks = [f(int(k), rng) for (_, f), k in zip(parts, counts) if k > 0]
    pts = np.concatenate(chunks, axis=0)
    return pts[rng.permutation(n)]


def _unit_vectors(k: int, rng: np.random.Generator) -> np.ndarray:
    """``[k, 3]`` float64 directions uniformly distributed on the unit sphere."""
    v = rng.standard_normal((k, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _sphere(radius: float, center=(0.0, 0.0, 0.0), half: int = 0) -> Part:
    """Sphere surface part; ``half=+1`` / ``-1`` keeps only the z >= / <= centre half."""

    def f(k, rng):
        v = _unit_vectors(k, rng)
        if half:
            v[:, 2] = half * np.abs(v[:, 2])
        return v * radius + np.asarray(center)

    return (4.0 * np.pi * radius**2) / (2.0 if half else 1.0), f


def _box(half, center=(0.0, 0.0, 0.0)) -> Part:
    """Surface of an axis-aligned box with half-extents ``half``."""
    h = np.asarray(half, dtype=np.float64)
    face_areas = 4.0 * np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])

    def f(k, rng):
        axis = rng.choice(3, size=k, p=face_areas / face_areas.sum())
        pts = rng.uniform(-1.0, 1.0, size=(k, 3)) * h
        sign = rng.choice(np.array([-1.0, 1.0]), size=k)
        rows = np.arange(k)
        pts[rows, axis] = sign * h[axis]
        return pts + np.asarray(center)

    return 2.0 * face_areas.sum(), f


def _disk(radius: float, z: float, inner: float = 0.0) -> Part:
    """Flat disk (or annulus with inner radius ``inner``) in the plane ``z``, normal +z."""

    def f(k, rng):
        r = np.sqrt(rng.uniform(inner**2, radius**2, size=k))
        t = rng.uniform(0.0, 2.0 * np.pi, size=k)
        return np.stack([r * np.cos(t), r * np.sin(t), np.full(k, z)], axis=1)

    return np.pi * (radius**2 - inner**2), f


def _tube(radius: float, z0: float, z1: float) -> Part:
    """Side surface of a z-aligned open cylinder from ``z0`` to ``z1``."""

    def f(k, rng):
        t = rng.uniform(0.0, 2.0 * np.pi, size=k)
        z = rng.uniform(z0, z1, size=k)
        return np.stack([radius * np.cos(t), radius * np.sin(t), z], axis=1)

    return 2.0 * np.pi * radius * (z1 - z0), f


def _cone_side(radius: float, z_base: float, z_apex: float) -> Part:
    """Lateral surface of a z-aligned cone (base circle at ``z_base``)."""
    height = z_apex - z_base

    def f(k, rng):
        s = np.sqrt(rng.uniform(0.0, 1.0, size=k))  # distance fraction from the apex
        t = rng.uniform(0.0, 2.0 * np.pi, size=k)
        r = radius * s
        return np.stack([r * np.cos(t), r * np.sin(t), z_apex - height * s], axis=1)

    return np.pi * radius * np.hypot(radius, height), f


def _triangles(tris) -> Part:
    """Triangle soup ``[T, 3, 3]`` (vertices), sampled area-weighted."""
    tris = np.asarray(tris, dtype=np.float64)
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    areas = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)

    def f(k, rng):
        idx = rng.choice(len(tris), size=k, p=areas / areas.sum())
        u, v = rng.uniform(size=(2, k, 1))
        flip = (u + v) > 1.0
        u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
        return tris[idx, 0] + u * e1[idx] + v * e2[idx]

    return float(areas.sum()), f


def _along_x(part: Part) -> Part:
    """Re-orient a z-aligned part so that its axis becomes x."""
    area, f = part
    return area, lambda k, rng: f(k, rng)[:, [2, 0, 1]]


# ------------------------------------------------------------------------------ shape classes


def _shape_sphere() -> list[Part]:
    return [_sphere(SPHERE_RADIUS)]


def _shape_cube() -> list[Part]:
    return [_box((CUBE_HALF,) * 3)]


def _shape_cylinder() -> list[Part]:
    r, h = CYLINDER_RADIUS, CYLINDER_HALF_HEIGHT
    return [_tube(r, -h, h), _disk(r, -h), _disk(r, h)]


def _shape_cone() -> list[Part]:
    return [_cone_side(0.7, -0.7, 0.7), _disk(0.7, -0.7)]


def _shape_torus() -> list[Part]:
    big, small = TORUS_MAJOR, TORUS_MINOR

    def f(k, rng):
        # Tube angle phi has density proportional to (R + r cos phi): rejection sampling.
        phis = []
        while sum(len(p) for p in phis) < k:
            phi = rng.uniform(0.0, 2.0 * np.pi, size=int(1.5 * k) + 16)
            keep = rng.uniform(0.0, big + small, size=phi.shape) < big + small * np.cos(phi)
            phis.append(phi[keep])
        phi = np.concatenate(phis)[:k]
        theta = rng.uniform(0.0, 2.0 * np.pi, size=k)
        ring = big + small * np.cos(phi)
        return np.stack([ring * np.cos(theta), ring * np.sin(theta), small * np.sin(phi)], 1)

    return [(4.0 * np.pi**2 * big * small, f)]


def _shape_pyramid() -> list[Part]:
    a, z0, z1 = 0.7, -0.6, 0.6
    c = [(-a, -a, z0), (a, -a, z0), (a, a, z0), (-a, a, z0)]
    apex = (0.0, 0.0, z1)
    sides = [(c[i], c[(i + 1) % 4], apex) for i in range(4)]
    base = [(c[0], c[1], c[2]), (c[0], c[2], c[3])]
    return [_triangles(sides + base)]


def _shape_plane() -> list[Part]:
    return [_box((0.9, 0.9, 0.02))]


def _shape_capsule() -> list[Part]:
    r, h = 0.35, 0.5
    return [_tube(r, -h, h), _sphere(r, (0.0, 0.0, h), half=1),
            _sphere(r, (0.0, 0.0, -h), half=-1)]


def _shape_table() -> list[Part]:
    parts = [_box((0.8, 0.55, 0.05), (0.0, 0.0, 0.35))]
    for x in (-0.7, 0.7):
        for y in (-0.45, 0.45):
            parts.append(_box((0.06, 0.06, 0.4), (x, y, -0.1)))
    return parts


def _shape_dumbbell() -> list[Part]:
    r, c = 0.35, 0.7
    return [_sphere(r, (-c, 0.0, 0.0)), _sphere(r, (c, 0.0, 0.0)),
            _along_x(_tube(0.08, -(c - r), c - r))]


def _shape_mushroom() -> list[Part]:
    cap, stem, z_bottom = 0.75, 0.2, -0.8
    return [_sphere(cap, half=1), _disk(cap, 0.0, inner=stem),
            _tube(stem, z_bottom, 0.0), _disk(stem, z_bottom)]


def _shape_cross() -> list[Part]:
    long_, thin = 0.9, 0.12
    return [_box((long_, thin, thin)), _box((thin, long_, thin)), _box((thin, thin, long_))]


_SHAPES: dict[str, Callable[[], list[Part]]] = {
    "sphere": _shape_sphere,
    "cube": _shape_cube,
    "cylinder": _shape_cylinder,
    "cone": _shape_cone,
    "torus": _shape_torus,
    "pyramid": _shape_pyramid,
    "plane": _shape_plane,
    "capsule": _shape_capsule,
    "table": _shape_table,
    "dumbbell": _shape_dumbbell,
    "mushroom": _shape_mushroom,
    "cross": _shape_cross,
}

SHAPE_CLASSES: tuple[str, ...] = tuple(_SHAPES)
"""Names of the shape classes; the label of a class is its position in this tuple."""


# --------------------------------------------------------------------------------- public API


def _check_n_points(n_points) -> int:
    try:
        n = operator.index(n_points)
    except TypeError:
        raise ValueError(f"n_points must be an integer >= 1, got {n_points!r}") from None
    if n < 1:
        raise ValueError(f"n_points must be an integer >= 1, got {n_points!r}")
    return n


def _check_split(split: str) -> int:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {sorted(SPLITS)}")
    return SPLITS[split]


def _check_classes(classes: Sequence[str]) -> tuple[str, ...]:
    names = tuple(classes)
    if not names:
        raise ValueError("classes must contain at least one shape name")
    unknown = [c for c in names if c not in _SHAPES]
    if unknown:
        raise ValueError(f"unknown shape class(es) {unknown}; expected names from {SHAPE_CLASSES}")
    if len(set(names)) != len(names):
        raise ValueError(f"classes contains duplicates: {list(names)}")
    return names


def sample_shape(name: str, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Sample points uniformly (area-weighted) on the surface of a canonical shape.

    Args:
        name: one of :data:`SHAPE_CLASSES`.
        n_points: number of points (>= 1).
        rng: numpy random generator.

    Returns:
        ``[n_points, 3]`` float32 array; the canonical shapes are roughly unit sized
        (bounded by a ball of radius about 1) and centred near the origin.
    """
    if name not in _SHAPES:
        raise ValueError(f"unknown shape {name!r}; expected one of {SHAPE_CLASSES}")
    n = _check_n_points(n_points)
    return _sample_parts(_SHAPES[name](), n, rng).astype(np.float32)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """``[3, 3]`` float64 rotation matrix, uniform on SO(3) (from a random unit quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _occlude(points: np.ndarray, rng: np.random.Generator,
             fraction: tuple[float, float] = OCCLUSION_FRACTION) -> np.ndarray:
    """Drop the points beyond a random plane, then re-sample back to the input size.

    The plane has a uniformly random normal and is placed so that a fraction drawn from
    ``fraction`` (a ``(low, high)`` range) of the points lies beyond it. Survivors are all
    kept and the missing rows are filled by sampling survivors with replacement.

    Args:
        points: ``[N, 3]`` float array.
    Returns:
        ``[N, 3]`` array (same dtype), rows drawn from ``points``, in random order.
    """
    n = len(points)
    proj = points @ _unit_vectors(1, rng)[0]
    cut = np.quantile(proj, 1.0 - rng.uniform(*fraction))
    kept = points[proj <= cut]
    if len(kept) == 0:  # only possible for tiny clouds
        return points
    fill = kept[rng.integers(0, len(kept), size=n - len(kept))]
    out = np.concatenate([kept, fill], axis=0)
    return out[rng.permutation(n)]


def _normalize(points: np.ndarray) -> np.ndarray:
    """Centre ``[N, 3]`` points at their centroid and scale the largest norm to 1."""
    points = points - points.mean(axis=0)
    radius = np.linalg.norm(points, axis=1).max()
    return points / radius if radius > 0 else points


def make_sample(index: int, split: str, n_points: int = 1024, seed: int = 0,
                classes: Sequence[str] = SHAPE_CLASSES) -> tuple[np.ndarray, int]:
    """Generate one augmented, labelled point cloud, deterministically.

    The label is ``index % len(classes)`` (so any contiguous range of indices is
    class-balanced) and the random stream is ``np.random.default_rng([seed, split_id,
    index])``: identical inputs give identical outputs, different seeds/splits differ.

    Args:
        index: sample index (>= 0).
        split: ``"train"``, ``"val"`` or ``"test"``.
        n_points: number of points (>= 1).
        seed: non-negative integer base seed.
        classes: the class names in label order (default :data:`SHAPE_CLASSES`).

    Returns:
        ``(points, label)``: ``points`` is a ``[n_points, 3]`` float32 array centred at
        its centroid with maximum norm 1; ``label`` is a python ``int``.
    """
    split_id = _check_split(split)
    n = _check_n_points(n_points)
    names = _check_classes(classes)
    index, seed = operator.index(index), operator.index(seed)
    if index < 0 or seed < 0:
        raise ValueError(f"index and seed must be non-negative, got {index} and {seed}")
    label = index % len(names)
    rng = np.random.default_rng([seed, split_id, index])

    pts = _sample_parts(_SHAPES[names[label]](), n, rng)
    pts = pts * np.exp(rng.uniform(*np.log(ANISO_RANGE), size=3))
    pts = pts @ _random_rotation(rng).T
    pts = pts * rng.uniform(*SCALE_RANGE)
    if rng.uniform() < OCCLUSION_PROB:
        pts = _occlude(pts, rng)
    pts = pts + rng.normal(0.0, NOISE_SIGMA, size=pts.shape)
    return _normalize(pts).astype(np.float32), label


class SyntheticShapes(Dataset):
    """Map-style dataset of procedurally generated shapes (see :func:`make_sample`).

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``.
        size: total number of samples; default ``DEFAULT_PER_CLASS[split] * num_classes``
            (100 / 20 / 40 per class).
        n_points: points per cloud (>= 1).
        seed: non-negative base seed.
        classes: class names in label order (a subset of :data:`SHAPE_CLASSES`).

    Items are ``dict(points=FloatTensor [n_points, 3], label=LongTensor [])``.
    """

    def __init__(self, split: str = "train", size: int | None = None,
                 n_points: int = 1024, seed: int = 0,
                 classes: Sequence[str] = SHAPE_CLASSES):
        _check_split(split)
        self.split = split
        self.n_points = _check_n_points(n_points)
        self.seed = operator.index(seed)
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        self.classes: list[str] = list(_check_classes(classes))
        self.num_classes = len(self.classes)
        if size is None:
            size = DEFAULT_PER_CLASS[split] * self.num_classes
        size = operator.index(size)
        if size < 0:
            raise ValueError(f"size must be non-negative, got {size}")
        self.size = size

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        j = operator.index(i)
        if j < 0:
            j += self.size
        if not 0 <= j < self.size:
            raise IndexError(f"index {i} out of range for SyntheticShapes of size {self.size}")
        pts, label = make_sample(j, self.split, self.n_points, self.seed, self.classes)
        return {"points": torch.from_numpy(pts),
                "label": torch.tensor(label, dtype=torch.long)}

    def __repr__(self) -> str:
        return (f"SyntheticShapes(split={self.split!r}, size={self.size}, "
                f"n_points={self.n_points}, seed={self.seed}, classes={len(self.classes)})")
