"""The simulated objects as unions of primitives, and the sizes of the labelled classes.

A primitive is ``("box", x, y, zc, l, w, h, yaw)``, ``("cyl", x, y, r, z0, z1)`` (vertical
cylinder) or ``("sph", x, y, z, r)``. Cars and vans are a body, a cabin and four wheels,
pedestrians legs, arms, torso and head, cyclists wheels, frame, handlebar and rider; every surface
lies :data:`INSET` inside the labelled box so that range noise keeps the object's points in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Labelled classes and their mean (l, w, h) in metres and standard deviations: KITTI-like spreads
#: (KITTI's training labels: Car l 3.9 +- 0.4, w 1.6 +- 0.1, h 1.5 +- 0.15; Pedestrian 0.8 +- 0.2,
#: 0.6 +- 0.1, 1.75 +- 0.1; Cyclist 1.75 +- 0.2, 0.6 +- 0.1, 1.75 +- 0.1).
LABEL_CLASSES = {"Car": ((3.9, 1.62, 1.53), (0.42, 0.1, 0.14)),
                 "Van": ((5.05, 1.92, 2.2), (0.45, 0.12, 0.22)),
                 "Pedestrian": ((0.8, 0.62, 1.75), (0.2, 0.1, 0.1)),
                 "Cyclist": ((1.76, 0.6, 1.73), (0.2, 0.1, 0.1))}

#: Correlations of (l, w), (l, h) and (w, h) per class: bigger cars are both longer and wider.
SIZE_CORRELATIONS = {"Car": (0.6, 0.2, 0.3), "Van": (0.5, 0.3, 0.3), "Pedestrian": (0.3, 0.1, 0.2),
                     "Cyclist": (0.2, 0.2, 0.2)}

#: Sizes are clipped at this many standard deviations from the mean.
SIZE_CLIP = 2.5

INSET = 0.03            # primitive surfaces lie this far inside the labelled box


@dataclass
class Primitive:
    """A LiDAR-frame primitive: ``kind`` (``box`` / ``cyl`` / ``sph``), its parameters ``p`` (as in
    the module docstring, z absolute), the object index that owns it (-1: a distractor), its
    albedo and its porosity (the fraction of rays that pass through it)."""
    kind: str
    p: tuple[float, ...]
    owner: int
    albedo: float
    porosity: float = 0.0


def box_part(x, y, z0, z1, l, w, yaw=0.0):
    """A box from ``z0`` to ``z1``: ``("box", x, y, zc, l, w, h, yaw)``."""
    return ("box", x, y, (z0 + z1) / 2, l, w, z1 - z0, yaw)


def sample_size(rng, cls):
    """``(l, w, h)`` of one object of class ``cls``: gaussian (:data:`LABEL_CLASSES`), correlated
    (:data:`SIZE_CORRELATIONS`), clipped at :data:`SIZE_CLIP` standard deviations."""
    mean, std = (np.asarray(v, dtype=np.float64) for v in LABEL_CLASSES[cls])
    r_lw, r_lh, r_wh = SIZE_CORRELATIONS[cls]
    corr = np.array([[1.0, r_lw, r_lh], [r_lw, 1.0, r_wh], [r_lh, r_wh, 1.0]])
    z = np.linalg.cholesky(corr) @ rng.normal(size=3)
    return tuple(float(v) for v in np.clip(mean + std * z, mean - SIZE_CLIP * std, mean + SIZE_CLIP * std))


def car_parts(l, w, h, rng, van=False):
    """``[(geometry, albedo)]`` of a car (hood-less box body for a van) in its own frame, z from the ground."""
    e = INSET
    paint = rng.uniform(0.05, 0.65)
    glass = 0.06 + 0.25 * paint
    parts = []
    if van:
        split = 0.3 * l                                   # the hood ends, the box body starts
        parts.append((box_part((split + l / 2 - e) / 2, 0, 0.3, 0.5 * h, l / 2 - e - split, w - 2 * e), paint))
        parts.append((box_part((split - l / 2 + e) / 2, 0, 0.3, h - e, split + l / 2 - e, w - 2 * e), paint))
    else:
        top = 0.58 * h
        parts.append((box_part(0, 0, 0.28, top, l - 2 * e, w - 2 * e), paint))
        parts.append((box_part(-0.06 * l, 0, top, h - e, 0.52 * l, 0.88 * w), glass))
    wx, wy = l / 2 - 0.85, w / 2 - e - 0.11
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append((box_part(sx * wx, sy * wy, 0.0, 0.64, 0.64, 0.22), 0.06))
    return parts


def pedestrian_parts(l, w, h, rng):
    """``[(geometry, albedo)]`` of a walking pedestrian in its own frame."""
    e = INSET
    sx, sy = l / 0.8, w / 0.62
    cloth = rng.uniform(0.1, 0.5)
    stride = rng.uniform(-1, 1)
    parts = []
    leg = 0.075 * min(1.0, sx, sy)
    for side in (-1, 1):
        parts.append((("cyl", side * stride * 0.14 * sx, side * 0.09 * sy, leg, 0.0, 0.48 * h), cloth))
        arm = box_part(-side * stride * 0.08 * sx, side * 0.2 * sy, 0.45 * h, 0.79 * h, 0.1 * min(1.0, sx), 0.09 * sy)
        parts.append((arm, cloth))
    parts.append((box_part(0, 0, 0.47 * h, 0.8 * h, 0.24 * sx, 0.34 * sy), cloth))
    r = 0.105
    parts.append((("sph", 0.0, 0.0, h - e - r, r), 0.35))
    return parts


def cyclist_parts(l, w, h, rng):
    """``[(geometry, albedo)]`` of a cyclist on a bicycle in its own frame."""
    e = INSET
    sx, sy, sz = l / 1.76, w / 0.6, h / 1.73
    cloth = rng.uniform(0.1, 0.5)
    parts = [(box_part(side * 0.5 * sx, 0, 0.0, 0.64 * sz, 0.64 * sx, 0.05), 0.1) for side in (-1, 1)]
    parts.append((box_part(0, 0, 0.45 * sz, 0.72 * sz, 0.8 * sx, 0.05), 0.4))
    parts.append((box_part(0.42 * sx, 0, 0.95 * sz, 1.02 * sz, 0.06, 0.45 * sy), 0.4))
    parts.append((box_part(-0.05 * sx, 0, 0.45 * sz, 0.95 * sz, 0.3 * sx, 0.3 * sy), cloth))
    parts.append((box_part(0.02 * sx, 0, 0.95 * sz, 1.45 * sz, 0.35 * sx, 0.4 * sy), cloth))
    r = 0.11
    parts.append((("sph", 0.12 * sx, 0.0, h - e - r, r), 0.35))
    return parts


def object_parts(cls, l, w, h, rng):
    """The parts of an object of class ``cls`` (Car, Van, Pedestrian or Cyclist)."""
    if cls in ("Car", "Van"):
        return car_parts(l, w, h, rng, van=cls == "Van")
    if cls == "Pedestrian":
        return pedestrian_parts(l, w, h, rng)
    return cyclist_parts(l, w, h, rng)


def place_parts(parts, box, ground_z, owner) -> list[Primitive]:
    """Object-frame parts (z from the ground) -> LiDAR-frame primitives of the object ``box``
    standing upright on the ground at height ``ground_z`` (the ground's height at its centre)."""
    x, y, _, _, _, _, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for geom, albedo in parts:
        kind, px, py = geom[0], geom[1], geom[2]
        wx, wy = x + c * px - s * py, y + s * px + c * py
        if kind == "box":
            _, _, _, zc, l, w, h, ryaw = geom
            out.append(Primitive("box", (wx, wy, ground_z + zc, l, w, h, yaw + ryaw), owner, albedo))
        elif kind == "cyl":
            _, _, _, r, z0, z1 = geom
            out.append(Primitive("cyl", (wx, wy, r, ground_z + z0, ground_z + z1), owner, albedo))
        else:
            _, _, _, z, r = geom
            out.append(Primitive("sph", (wx, wy, ground_z + z, r), owner, albedo))
    return out
