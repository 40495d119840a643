"""Procedurally generated part-segmentation data (the embedded default part-seg data set).

Four categories of objects composed of labelled surface pieces (canonical frame: z up):

========== ===================== ===============
category   parts (local order)   global part ids
========== ===================== ===============
table      top, legs             0, 1
lamp       base, stem, shade     2, 3, 4
mushroom   cap, stem             5, 6
rocket     body, nose, fins      7, 8, 9
========== ===================== ===============

Global part ids are contiguous per category, as in ShapeNetPart. Pipeline of
:func:`make_part_sample`, from the stream ``np.random.default_rng([seed, split_id, index, SALT])``:

1. The object's proportions (sizes of its parts) are drawn from per-category ranges.
2. Points are sampled area-weighted on its surface pieces (the samplers of
   :mod:`pointenet.data.synthetic`), each with the outward unit normal of its piece and its part id.
3. Mild anisotropic scaling (per axis, log-uniform in :data:`ANISO_RANGE`; normals transformed
   by the inverse scaling and renormalised), a uniform random rotation about the up (z) axis and
   a global scale uniform in :data:`SCALE_RANGE`.
4. Gaussian noise of sigma ``NOISE_SIGMA`` on xyz (after the global scale, so the scale sets the
   relative noise strength), then xyz centred and scaled into the unit sphere.
"""

from __future__ import annotations

import operator
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from .synthetic import (NOISE_SIGMA, _box, _check_n_points, _check_split, _cone_side, _disk,
                        _sphere, _triangles, _tube)
from .transforms import normalize_unit_sphere

__all__ = ["PART_NAMES", "CATEGORIES", "DEFAULT_PER_CATEGORY", "make_part_sample", "SyntheticParts"]

PART_NAMES: dict[str, tuple[str, ...]] = {
    "table": ("top", "legs"),
    "lamp": ("base", "stem", "shade"),
    "mushroom": ("cap", "stem"),
    "rocket": ("body", "nose", "fins"),
}
"""Part names of each category, in local part order."""

CATEGORIES: tuple[str, ...] = tuple(PART_NAMES)
"""Category names; the category id is the position in this tuple."""

DEFAULT_PER_CATEGORY: dict[str, int] = {"train": 60, "val": 12, "test": 24}
"""Default number of samples per category for each split."""

SCALE_RANGE = (0.8, 1.25)
ANISO_RANGE = (0.9, 1.1)
SALT = 0x9A27  # keeps these streams apart from SyntheticShapes' streams of the same (seed, split, index)

NormalFn = Callable[[np.ndarray], np.ndarray]
Surface = tuple[float, Callable, NormalFn]
"""``(area, sampler(k, rng) -> points [k, 3], normals(points [k, 3]) -> unit normals [k, 3])``."""
Piece = tuple[Surface, int]  # a surface and its local part id


def _parts_of_category() -> list[list[int]]:
    out, start = [], 0
    for names in PART_NAMES.values():
        out.append(list(range(start, start + len(names))))
        start += len(names)
    return out


PARTS_OF_CATEGORY: list[list[int]] = _parts_of_category()
NUM_PARTS = sum(len(p) for p in PARTS_OF_CATEGORY)

# ---------------------------------------------------------------------- surfaces with normals


def _const(normal) -> NormalFn:
    n = np.asarray(normal, dtype=np.float64)
    return lambda p: np.broadcast_to(n, p.shape)


def _disk_n(radius: float, z: float, up: bool, inner: float = 0.0) -> Surface:
    """Disk (annulus) at height ``z``; normal +z when ``up`` else -z."""
    return (*_disk(radius, z, inner), _const((0.0, 0.0, 1.0 if up else -1.0)))


def _tube_n(radius: float, z0: float, z1: float) -> Surface:
    """Open z-aligned cylinder side; radial normals."""
    return (*_tube(radius, z0, z1), lambda p: np.column_stack([p[:, :2] / radius, np.zeros(len(p))]))


def _hemisphere_n(radius: float, z: float) -> Surface:
    """Upper half sphere centred at ``(0, 0, z)``; normals point away from the centre."""
    c = np.array([0.0, 0.0, z])
    return (*_sphere(radius, c, half=1), lambda p: (p - c) / radius)


def _cone_n(radius: float, z_base: float, z_apex: float) -> Surface:
    """Lateral cone surface (apex above the base); normals ``(h * radial, r) / slant``."""
    h = z_apex - z_base
    slant = np.hypot(radius, h)

    def normals(p):
        rho = np.maximum(np.hypot(p[:, 0], p[:, 1]), 1e-12)
        return np.column_stack([h * p[:, 0] / rho, h * p[:, 1] / rho, np.full(len(p), radius)]) / slant

    return (*_cone_side(radius, z_base, z_apex), normals)


def _box_n(half, center) -> Surface:
    """Axis-aligned box surface; each point gets the normal of the face it lies on."""
    h, c = np.asarray(half, dtype=np.float64), np.asarray(center, dtype=np.float64)

    def normals(p):
        d = (p - c) / h
        axis = np.abs(d).argmax(1)
        n = np.zeros_like(p)
        n[np.arange(len(p)), axis] = np.sign(d[np.arange(len(p)), axis])
        return n

    return (*_box(half, center), normals)


def _fin_n(angle: float, r0: float, width: float, height: float, drop: float, thick: float) -> list[Surface]:
    """A triangular fin in the vertical plane at ``angle``, as two faces ``thick`` apart."""
    d = np.array([np.cos(angle), np.sin(angle), 0.0])
    m = np.array([-d[1], d[0], 0.0])  # normal of the fin's plane
    tri = np.array([r0 * d, r0 * d + [0.0, 0.0, height], (r0 + width) * d - [0.0, 0.0, drop]])
    return [(*_triangles([tri + s * 0.5 * thick * m]), _const(s * m)) for s in (1.0, -1.0)]


# --------------------------------------------------------------------------------- categories


def _table(rng) -> list[Piece]:
    tx, ty, tt = rng.uniform(0.6, 0.9), rng.uniform(0.4, 0.6), rng.uniform(0.03, 0.06)
    hl, lw = rng.uniform(0.3, 0.5), rng.uniform(0.04, 0.07)
    pieces = [(_box_n((tx, ty, tt), (0.0, 0.0, 2 * hl + tt)), 0)]
    inset = rng.uniform(0.0, 0.1)
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (tx - lw - inset), sy * (ty - lw - inset), hl)
            pieces.append((_box_n((lw, lw, hl), c), 1))
    return pieces


def _lamp(rng) -> list[Piece]:
    rb, hb, rs = rng.uniform(0.3, 0.45), rng.uniform(0.04, 0.1), rng.uniform(0.03, 0.05)
    top = hb + rng.uniform(0.6, 1.0)
    rsh, zsh, hsh = rng.uniform(0.3, 0.5), top - rng.uniform(0.1, 0.2), rng.uniform(0.3, 0.45)
    return [(_tube_n(rb, 0.0, hb), 0), (_disk_n(rb, hb, True, inner=rs), 0), (_disk_n(rb, 0.0, False), 0),
            (_tube_n(rs, hb, top), 1),
            (_cone_n(rsh, zsh, zsh + hsh), 2)]


def _mushroom(rng) -> list[Piece]:
    rc, rs, hs = rng.uniform(0.5, 0.8), rng.uniform(0.12, 0.25), rng.uniform(0.4, 0.8)
    return [(_hemisphere_n(rc, hs), 0), (_disk_n(rc, hs, False, inner=rs), 0),
            (_tube_n(rs, 0.0, hs), 1), (_disk_n(rs, 0.0, False), 1)]


def _rocket(rng) -> list[Piece]:
    rb, length, nose = rng.uniform(0.12, 0.2), rng.uniform(1.0, 1.5), rng.uniform(0.25, 0.5)
    pieces = [(_tube_n(rb, 0.0, length), 0), (_disk_n(rb, 0.0, False), 0),
              (_cone_n(rb, length, length + nose), 1)]
    n_fins, width, height = int(rng.integers(3, 5)), rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.5)
    drop = rng.uniform(0.0, 0.1)
    for j in range(n_fins):
        pieces += [(f, 2) for f in _fin_n(2 * np.pi * j / n_fins, rb, width, height, drop, 0.02)]
    return pieces


_BUILDERS: dict[str, Callable[[np.random.Generator], list[Piece]]] = {
    "table": _table, "lamp": _lamp, "mushroom": _mushroom, "rocket": _rocket,
}

# ----------------------------------------------------------------------------------- sampling


def _sample_pieces(pieces: list[Piece], n: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-weighted samples of labelled surfaces: xyz ``[n, 3]``, normals ``[n, 3]`` float64,
    local part ids ``[n]`` int64, in random order."""
    areas = np.array([s[0] for s, _ in pieces])
    counts = rng.multinomial(n, areas / areas.sum())
    xyz, nrm, lab = [], [], []
    for ((_, sampler, normals), label), k in zip(pieces, counts):
        if k:
            p = sampler(int(k), rng)
            xyz.append(p), nrm.append(normals(p)), lab.append(np.full(k, label, dtype=np.int64))
    perm = rng.permutation(n)
    return np.concatenate(xyz)[perm], np.concatenate(nrm)[perm], np.concatenate(lab)[perm]


def _rotation_z(angle: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``angle`` about the z axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_part_sample(index: int, split: str = "train", num_points: int = 1024,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Generate one labelled object, deterministically from ``(seed, split, index)``.

    The category is ``index % len(CATEGORIES)``.

    Returns:
        ``(points, seg, category)``: ``points`` float32 ``[num_points, 6]`` (xyz in the unit
        sphere, centred at the centroid; unit outward normals), ``seg`` int64 ``[num_points]``
        global part ids (within ``PARTS_OF_CATEGORY[category]``), ``category`` a python int.
    """
    split_id, n = _check_split(split), _check_n_points(num_points)
    index, seed = operator.index(index), operator.index(seed)
    if index < 0 or seed < 0:
        raise ValueError(f"index and seed must be non-negative, got {index} and {seed}")
    cat = index % len(CATEGORIES)
    rng = np.random.default_rng([seed, split_id, index, SALT])
    xyz, nrm, local = _sample_pieces(_BUILDERS[CATEGORIES[cat]](rng), n, rng)
    aniso = np.exp(rng.uniform(*np.log(ANISO_RANGE), size=3))
    rot = _rotation_z(rng.uniform(0.0, 2 * np.pi))
    xyz = (xyz * aniso) @ rot.T * rng.uniform(*SCALE_RANGE)
    nrm = (nrm / aniso) @ rot.T
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    xyz += rng.normal(0.0, NOISE_SIGMA, size=xyz.shape)
    points = normalize_unit_sphere(np.concatenate([xyz, nrm], axis=1))
    return points, local + PARTS_OF_CATEGORY[cat][0], cat


class SyntheticParts(Dataset):
    """Map-style part-segmentation data set of generated objects (see :func:`make_part_sample`).

    Args:
        split: ``"train"``, ``"val"`` or ``"test"`` (each has its own random streams).
        size: total number of samples; default ``DEFAULT_PER_CATEGORY[split] * 4`` (60 / 12 / 24
            per category).
        num_points: points per object (>= 1).
        seed: non-negative base seed.

    Items: ``dict(points=float32 [num_points, 6] (xyz + normals), seg=int64 [num_points] global
    part ids, category=int64 scalar)``. Attributes: ``categories``, ``num_categories``,
    ``num_parts`` (10), ``parts_of_category`` (``[[0, 1], [2, 3, 4], [5, 6], [7, 8, 9]]``),
    ``part_names`` (per category, its part names).
    """

    def __init__(self, split: str = "train", size: int | None = None, num_points: int = 1024,
                 seed: int = 0):
        _check_split(split)
        self.split, self.num_points = split, _check_n_points(num_points)
        self.seed = operator.index(seed)
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")
        self.categories: list[str] = list(CATEGORIES)
        self.num_categories = len(self.categories)
        self.num_parts = NUM_PARTS
        self.parts_of_category = [list(p) for p in PARTS_OF_CATEGORY]
        self.part_names = [list(PART_NAMES[c]) for c in self.categories]
        default = DEFAULT_PER_CATEGORY[split] * self.num_categories
        self.size = operator.index(default if size is None else size)
        if self.size < 0:
            raise ValueError(f"size must be non-negative, got {size}")

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        j = operator.index(i)
        j = j + self.size if j < 0 else j
        if not 0 <= j < self.size:
            raise IndexError(f"index {i} out of range for SyntheticParts of size {self.size}")
        pts, seg, cat = make_part_sample(j, self.split, self.num_points, self.seed)
        return {"points": torch.from_numpy(pts), "seg": torch.from_numpy(seg),
                "category": torch.tensor(cat, dtype=torch.long)}

    def __repr__(self) -> str:
        return (f"SyntheticParts(split={self.split!r}, size={self.size}, num_points={self.num_points}, "
                f"seed={self.seed})")
