"""A LiDAR street-scene simulator that writes KITTI-format object-detection frames.

Each frame is a procedurally generated street (road with lanes and markings, sidewalks,
buildings, fences, hedges, poles, trees, clutter) populated with **cars, vans, pedestrians and
cyclists** placed on the ground without overlapping each other, scanned by a spinning 64-beam
sensor modelled on the Velodyne HDL-64E of KITTI, by analytic ray casting in vectorised numpy.

Sensor model (:class:`Sensor`, all defaults KITTI-like):

* mounted ``1.73 m`` above a flat ground plane (the LiDAR frame's origin; ground at ``z = -1.73``);
* 64 beams, elevations ``+2.0 .. -8.33 deg`` (32 beams, ~1/3 deg apart) and ``-8.83 .. -24.8 deg``
  (32 beams, ~1/2 deg apart), as the HDL-64E's two laser blocks;
* full 360 deg sweep at ``0.17 deg`` azimuth resolution (2,118 rays per beam), a fixed per-beam
  azimuth offset (as the lasers' rotational calibration) and a random start phase per frame;
* maximum range 120 m, nearest hit per ray, gaussian range noise (sigma 2 cm), random dropout
  (5 %, plus up to 20 % more for dark surfaces at long range);
* reflectance in ``[0, 1]``: the surface's albedo times ``0.3 + 0.7 cos(incidence)`` plus noise
  (road ~0.15, lane markings ~0.7, car paint 0.05-0.65, glass, tyres, walls, foliage ...).
  Foliage and hedges are porous: part of the rays pass through them.

Point density therefore falls with distance exactly as on a real sensor (fewer rays reach a
farther object).

Objects are unions of primitives: cars and vans (body, cabin, four wheels), pedestrians (legs,
torso, arms, head), cyclists (wheels, frame, handlebar, rider); distractors are cuboids (walls,
fences, hedges, bins), vertical cylinders (poles, trunks) and spheres (tree canopies).  Primitive
surfaces lie 3 cm inside the labelled box so that range noise keeps the object's points in it.

Labels (one :func:`pointenet.data.kitti_label.read_label`-style annotation per frame) cover the
objects in the camera's field of view, with a fixed KITTI calibration (:data:`CALIB`, the values of
a typical KITTI frame) and a 1242 x 375 image:

* the 2D box is the projection of the 3D box (:func:`pointenet.data.kitti.boxes_to_image_bbox`),
  clipped to the image; ``truncated`` is the fraction of the unclipped projected box outside it;
* ``occluded`` from the fraction ``f`` of the rays reaching the object's shape that were stopped by
  something nearer: 0 (``f < 0.15``), 1 (``f < 0.5``), 2 (otherwise), 3 (unknown: fewer than 10
  rays reach the object);
* an object with fewer than 5 LiDAR points (or none at all) becomes a ``DontCare`` region.

Every frame is a pure function of its seed.  :func:`write_simulated_kitti` writes
``ROOT/training/{velodyne,label_2,calib,image_2}`` and ``ROOT/ImageSets/{train,val,trainval}.txt``;
frame ``i`` of ``write_simulated_kitti(root, n, seed)`` is ``simulate_frame((seed, i))``.
"""

from __future__ import annotations

import math
import os
import struct
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .kitti import Calibration, boxes_lidar_to_camera, boxes_to_image_bbox, observation_angle, wrap_angle
from .kitti_label import empty_annotation, write_label

__all__ = ["Sensor", "CALIB", "IMAGE_SIZE", "HDL64_ELEVATIONS_DEG", "default_calibration", "blank_png",
           "simulate_frame", "write_simulated_kitti", "LABEL_CLASSES"]

PathLike = Union[str, os.PathLike]

#: ``(height, width)`` of the simulated camera image (KITTI's most common size).
IMAGE_SIZE = (375, 1242)

#: KITTI calibration of a typical frame (drive 2011_09_26): the matrices written to every ``calib`` file.
CALIB = {
    "P0": [7.070493e+02, 0.0, 6.040814e+02, 0.0, 0.0, 7.070493e+02, 1.805066e+02, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [7.070493e+02, 0.0, 6.040814e+02, -3.797842e+02, 0.0, 7.070493e+02, 1.805066e+02, 0.0,
           0.0, 0.0, 1.0, 0.0],
    "P2": [7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01, 0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01,
           0.0, 0.0, 1.0, 4.981016e-03],
    "P3": [7.070493e+02, 0.0, 6.040814e+02, -3.341081e+02, 0.0, 7.070493e+02, 1.805066e+02, 2.330660e+00,
           0.0, 0.0, 1.0, 3.201153e-03],
    "R0_rect": [9.999128e-01, 1.009263e-02, -8.511932e-03, -1.012729e-02, 9.999406e-01, -4.037671e-03,
                8.470675e-03, 4.123522e-03, 9.999556e-01],
    "Tr_velo_to_cam": [6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02, -1.162982e-03,
                       2.749836e-03, -9.999955e-01, -6.127237e-02, 9.999753e-01, 6.931141e-03,
                       -1.143899e-03, -3.321029e-01],
    "Tr_imu_to_velo": [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01, -7.854027e-04,
                       9.998898e-01, -1.482298e-02, 3.195559e-01, 2.024406e-03, 1.482454e-02,
                       9.998881e-01, -7.997231e-01],
}

#: HDL-64E-like beam elevations (degrees), upper block then lower block.
HDL64_ELEVATIONS_DEG = tuple(np.round(np.concatenate([np.linspace(2.0, -8.33, 32),
                                                      np.linspace(-8.83, -24.8, 32)]), 4).tolist())

#: Labelled classes and their mean (l, w, h) in metres and standard deviations.
LABEL_CLASSES = {"Car": ((3.9, 1.62, 1.53), (0.25, 0.08, 0.08)),
                 "Van": ((5.0, 1.92, 2.15), (0.3, 0.08, 0.12)),
                 "Pedestrian": ((0.8, 0.62, 1.75), (0.12, 0.07, 0.09)),
                 "Cyclist": ((1.76, 0.6, 1.73), (0.1, 0.05, 0.07))}

MIN_POINTS = 5          # fewer LiDAR points than this: DontCare
_INSET = 0.03           # primitive surfaces lie this far inside the labelled box
_MIN_RAYS_KNOWN = 10    # fewer rays reaching an object: occlusion level 3 (unknown)


@dataclass(frozen=True)
class Sensor:
    """The simulated spinning LiDAR (defaults: a KITTI HDL-64E at 10 Hz)."""
    height: float = 1.73
    elevations_deg: Tuple[float, ...] = HDL64_ELEVATIONS_DEG
    azimuth_resolution_deg: float = 0.17
    max_range: float = 120.0
    range_noise: float = 0.02
    dropout: float = 0.05
    far_dropout: float = 0.2
    reflectance_noise: float = 0.02

    @property
    def num_azimuths(self) -> int:
        return int(round(360.0 / self.azimuth_resolution_deg))


def default_calibration() -> Calibration:
    """The fixed KITTI calibration (:data:`CALIB`) used for every simulated frame."""
    extra = {k: CALIB[k] for k in ("P0", "P1", "P3", "Tr_imu_to_velo")}
    return Calibration.from_matrices(CALIB["P2"], CALIB["R0_rect"], CALIB["Tr_velo_to_cam"], extra=extra)


def blank_png(height: int, width: int) -> bytes:
    """A valid black 8-bit grayscale PNG of ``height x width`` pixels, written with zlib."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"\x00" * ((width + 1) * height)  # filter byte 0 + one zero byte per pixel, per row
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


# --------------------------------------------------------------------------------------------
# primitives: ("box", x, y, zc, l, w, h, yaw) | ("cyl", x, y, r, z0, z1) | ("sph", x, y, z, r)
# every primitive carries an owner (object index or -1 for distractors), albedo and porosity


@dataclass
class _Prim:
    kind: str
    p: Tuple[float, ...]
    owner: int
    albedo: float
    porosity: float = 0.0


def _box_part(x, y, z0, z1, l, w, yaw=0.0):
    return ("box", x, y, (z0 + z1) / 2, l, w, z1 - z0, yaw)


def _car_parts(l, w, h, rng, van=False):
    e = _INSET
    paint = rng.uniform(0.05, 0.65)
    glass = 0.06 + 0.25 * paint
    parts = []
    if van:
        split = 0.3 * l                                   # the hood ends, the box body starts
        parts.append((_box_part((split + l / 2 - e) / 2, 0, 0.3, 0.5 * h, l / 2 - e - split, w - 2 * e), paint))
        parts.append((_box_part((split - l / 2 + e) / 2, 0, 0.3, h - e, split + l / 2 - e, w - 2 * e), paint))
    else:
        top = 0.58 * h
        parts.append((_box_part(0, 0, 0.28, top, l - 2 * e, w - 2 * e), paint))
        parts.append((_box_part(-0.06 * l, 0, top, h - e, 0.52 * l, 0.88 * w), glass))
    wx, wy = l / 2 - 0.85, w / 2 - e - 0.11
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append((_box_part(sx * wx, sy * wy, 0.0, 0.64, 0.64, 0.22), 0.06))
    return parts


def _pedestrian_parts(l, w, h, rng):
    e = _INSET
    sx, sy = l / 0.8, w / 0.62
    cloth = rng.uniform(0.1, 0.5)
    stride = rng.uniform(-1, 1)
    parts = []
    for side in (-1, 1):
        parts.append((("cyl", side * stride * 0.14 * sx, side * 0.09 * sy, 0.075, 0.0, 0.48 * h), cloth))
        parts.append((_box_part(-side * stride * 0.08 * sx, side * 0.215 * sy, 0.45 * h, 0.79 * h, 0.1, 0.09 * sy), cloth))
    parts.append((_box_part(0, 0, 0.47 * h, 0.8 * h, 0.24 * sx, 0.34 * sy), cloth))
    r = 0.105
    parts.append((("sph", 0.0, 0.0, h - e - r, r), 0.35))
    return parts


def _cyclist_parts(l, w, h, rng):
    e = _INSET
    sx, sy, sz = l / 1.76, w / 0.6, h / 1.73
    cloth = rng.uniform(0.1, 0.5)
    parts = [(_box_part(side * 0.5 * sx, 0, 0.0, 0.64 * sz, 0.64 * sx, 0.05), 0.1) for side in (-1, 1)]
    parts.append((_box_part(0, 0, 0.45 * sz, 0.72 * sz, 0.8 * sx, 0.05), 0.4))
    parts.append((_box_part(0.42 * sx, 0, 0.95 * sz, 1.02 * sz, 0.06, 0.5 * sy), 0.4))
    parts.append((_box_part(-0.05 * sx, 0, 0.45 * sz, 0.95 * sz, 0.3 * sx, 0.3 * sy), cloth))
    parts.append((_box_part(0.02 * sx, 0, 0.95 * sz, 1.45 * sz, 0.35 * sx, 0.4 * sy), cloth))
    r = 0.11
    parts.append((("sph", 0.12 * sx, 0.0, h - e - r, r), 0.35))
    return parts


def _place_parts(parts, box, ground_z, owner) -> List[_Prim]:
    """Object-frame parts (z from the ground) -> LiDAR-frame primitives of the object ``box``."""
    x, y, _, _, _, _, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for geom, albedo in parts:
        kind, px, py = geom[0], geom[1], geom[2]
        wx, wy = x + c * px - s * py, y + s * px + c * py
        if kind == "box":
            _, _, _, zc, l, w, h, ryaw = geom
            out.append(_Prim("box", (wx, wy, ground_z + zc, l, w, h, yaw + ryaw), owner, albedo))
        elif kind == "cyl":
            _, _, _, r, z0, z1 = geom
            out.append(_Prim("cyl", (wx, wy, r, ground_z + z0, ground_z + z1), owner, albedo))
        else:
            _, _, _, z, r = geom
            out.append(_Prim("sph", (wx, wy, ground_z + z, r), owner, albedo))
    return out


# --------------------------------------------------------------------------------------------
# ray casting against one primitive (rays from the origin, unit directions d [n, 3])


def _hit_box(d, p):
    cx, cy, cz, l, w, h, yaw = p
    c, s = math.cos(yaw), math.sin(yaw)
    o = np.array([-(c * cx + s * cy), s * cx - c * cy, -cz])
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    dl[np.abs(dl) < 1e-12] = 1e-12
    half = np.array([l / 2, w / 2, h / 2])
    inv = 1.0 / dl
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    tmin = np.minimum(t1, t2)
    tnear = tmin.max(1)
    tfar = np.maximum(t1, t2).min(1)
    hit = (tnear <= tfar) & (tnear > 0)
    axis = tmin.argmax(1)
    cos = np.abs(np.take_along_axis(dl, axis[:, None], 1)[:, 0])
    return np.where(hit, tnear, np.inf), cos


def _hit_cylinder(d, p):
    cx, cy, r, z0, z1 = p
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = np.maximum(dx * dx + dy * dy, 1e-12)
    b = -2.0 * (cx * dx + cy * dy)
    cc = cx * cx + cy * cy - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore"):
        ts = (-b - np.sqrt(disc)) / (2 * a)
    z = ts * dz
    side = (disc >= 0) & (ts > 0) & (z >= z0) & (z <= z1)
    t = np.where(side, ts, np.inf)
    with np.errstate(invalid="ignore"):
        nx, ny = (ts * dx - cx) / r, (ts * dy - cy) / r
    cos = np.abs(dx * nx + dy * ny)
    for zc, sign in ((z1, -1.0), (z0, 1.0)):   # top cap seen from above / bottom cap from below
        if zc * sign > 0:
            with np.errstate(divide="ignore", invalid="ignore"):
                tc = zc / dz
            ok = (dz * sign > 0) & (tc > 0) & ((tc * dx - cx) ** 2 + (tc * dy - cy) ** 2 <= r * r) & (tc < t)
            t = np.where(ok, tc, t)
            cos = np.where(ok, np.abs(dz), cos)
    return t, cos


def _hit_sphere(d, p):
    cx, cy, cz, r = p
    dc = d @ np.array([cx, cy, cz])
    disc = dc * dc - (cx * cx + cy * cy + cz * cz - r * r)
    with np.errstate(invalid="ignore"):
        t = dc - np.sqrt(disc)
    ok = (disc >= 0) & (t > 0)
    t = np.where(ok, t, np.inf)
    with np.errstate(invalid="ignore"):
        cos = np.abs(dc - t) / r  # |d . (t d - c)| / r
    return t, np.nan_to_num(cos)


_HIT = {"box": _hit_box, "cyl": _hit_cylinder, "sph": _hit_sphere}


def _bounds(prim: _Prim):
    """BEV bounding circle (x, y, radius) and z range of a primitive."""
    p = prim.p
    if prim.kind == "box":
        x, y, z, l, w, h, _ = p
        return x, y, 0.5 * math.hypot(l, w), z - h / 2, z + h / 2
    if prim.kind == "cyl":
        x, y, r, z0, z1 = p
        return x, y, r, z0, z1
    x, y, z, r = p
    return x, y, r, z - r, z + r


class _Caster:
    """Nearest-hit ray casting on the sensor's (beam x azimuth) grid."""

    def __init__(self, sensor: Sensor, phase: float):
        self.sensor = sensor
        el = np.deg2rad(np.sort(np.asarray(sensor.elevations_deg, dtype=np.float64)))
        self.el = el
        self.n_az = sensor.num_azimuths
        self.res = 2 * math.pi / self.n_az
        offsets = np.random.default_rng(1234).random(len(el))  # fixed per-laser azimuth calibration
        self.az0 = -math.pi + phase
        az = self.az0 + (np.arange(self.n_az)[None, :] + offsets[:, None]) * self.res
        ce = np.cos(el)[:, None]
        self.dirs = np.stack([ce * np.cos(az), ce * np.sin(az), np.broadcast_to(np.sin(el)[:, None], az.shape)], -1)
        dz = self.dirs[..., 2]
        with np.errstate(divide="ignore"):
            tg = np.where(dz < 0, -sensor.height / dz, np.inf)
        self.t = tg
        self.cos = np.abs(dz).copy()
        self.prim = np.full(tg.shape, -1, dtype=np.int32)  # -1: ground or nothing

    def window(self, prim: _Prim):
        x, y, r, z0, z1 = _bounds(prim)
        d = math.hypot(x, y)
        if d <= r + 0.05:
            az_idx = np.arange(self.n_az)
            d_min = 0.05
        else:
            half = math.asin(min(1.0, r / d))
            a = math.atan2(y, x)
            j0 = int(math.floor((a - half - self.az0) / self.res)) - 2
            j1 = int(math.ceil((a + half - self.az0) / self.res)) + 1
            az_idx = np.arange(self.n_az) if j1 - j0 + 1 >= self.n_az else np.arange(j0, j1 + 1) % self.n_az
            d_min = d - r
        d_max = d + r
        el_hi = math.atan2(z1, d_min if z1 > 0 else d_max)
        el_lo = math.atan2(z0, d_min if z0 < 0 else d_max)
        b0 = int(np.searchsorted(self.el, el_lo - 1e-9, "left"))
        b1 = int(np.searchsorted(self.el, el_hi + 1e-9, "right"))
        return b0, b1, az_idx

    def cast(self, prims: List[_Prim], rng) -> Dict[int, List[np.ndarray]]:
        """Cast every primitive; returns, per owner >= 0, the flat indices of the rays its shape stops."""
        reached: Dict[int, List[np.ndarray]] = {}
        max_range = self.sensor.max_range
        for k, prim in enumerate(prims):
            b0, b1, az_idx = self.window(prim)
            if b1 <= b0 or az_idx.size == 0:
                continue
            ix = (slice(b0, b1), az_idx)
            d = self.dirs[ix].reshape(-1, 3)
            t, cos = _HIT[prim.kind](d, prim.p)
            if prim.porosity > 0:
                t = np.where(rng.random(t.shape) < prim.porosity, np.inf, t)
            hit = t < max_range
            if not hit.any():
                continue
            shape = (b1 - b0, az_idx.size)
            t, cos, hit = t.reshape(shape), cos.reshape(shape), hit.reshape(shape)
            if prim.owner >= 0:
                flat = (np.arange(b0, b1)[:, None] * self.n_az + az_idx[None, :])[hit]
                reached.setdefault(prim.owner, []).append(flat)
            cur = self.t[ix]
            better = t < cur
            self.t[ix] = np.where(better, t, cur)
            self.cos[ix] = np.where(better, cos, self.cos[ix])
            self.prim[ix] = np.where(better, k, self.prim[ix])
        return reached


# --------------------------------------------------------------------------------------------
# scene generation (in a road frame: X along the road, Y to the left, road centre Y = 0)


class _Layout:
    """Non-overlapping BEV footprints, tested with a radius pre-check and exact :func:`bev_iou`."""

    def __init__(self):
        self.boxes: List[Tuple[float, ...]] = []   # (x, y, l, w, yaw) road frame, already inflated
        self.circles = np.zeros((0, 3))

    def free(self, box5, margin: float) -> bool:
        x, y, l, w, yaw = box5
        l, w = l + margin, w + margin
        r = 0.5 * math.hypot(l, w)
        if not len(self.boxes):
            return True
        near = np.hypot(self.circles[:, 0] - x, self.circles[:, 1] - y) < self.circles[:, 2] + r
        if not near.any():
            return True
        import torch

        from ..ops.boxes import bev_iou
        others = torch.tensor([self.boxes[i] for i in np.flatnonzero(near)], dtype=torch.float64)
        iou = bev_iou(torch.tensor([[x, y, l, w, yaw]], dtype=torch.float64), others)
        return not bool((iou > 0).any())

    def add(self, box5, margin: float = 0.0) -> None:
        x, y, l, w, yaw = box5
        self.boxes.append((x, y, l + margin, w + margin, yaw))
        self.circles = np.vstack([self.circles, [x, y, 0.5 * math.hypot(l + margin, w + margin)]])

    def try_add(self, box5, margin: float) -> bool:
        if self.free(box5, margin):
            self.add(box5)
            return True
        return False


def _sample_size(rng, cls):
    mean, std = LABEL_CLASSES[cls]
    mean, std = np.asarray(mean), np.asarray(std)
    return tuple(np.clip(rng.normal(mean, std), mean - 2.5 * std, mean + 2.5 * std))


def _generate_scene(rng):
    """Labelled objects ``[(cls, (X, Y, l, w, h, yaw))]`` and distractor primitives (road frame).

    Returns ``(objects, distractors, road)`` where ``distractors`` are ``(geom, albedo, porosity)``
    with z measured from the ground, and ``road`` the parameters of the ground's markings.
    """
    n_lanes = int(rng.choice([2, 2, 3, 4]))
    lane_w = rng.uniform(3.0, 3.7)
    travel = n_lanes * lane_w / 2                     # half width of the travel lanes
    parking = {side: rng.random() < 0.65 for side in (-1, 1)}
    edge = {side: travel + 2.3 * parking[side] for side in (-1, 1)}   # |Y| of each kerb
    lanes = -travel + (np.arange(n_lanes) + 0.5) * lane_w
    forward = np.arange(n_lanes) < n_lanes / 2       # right-hand traffic: right lanes go +X
    y_ego = float(rng.choice(lanes[forward])) + rng.normal(0, 0.2)
    sidewalk = rng.uniform(2.0, 5.0)
    road = {"edges": (-edge[-1], edge[1]), "travel": travel, "y_ego": y_ego, "heading": rng.uniform(-0.12, 0.12),
            "lanes": lanes, "asphalt": rng.uniform(0.1, 0.2), "pavement": rng.uniform(0.22, 0.4)}
    layout = _Layout()
    layout.add((-0.9, y_ego, 4.6, 2.0, 0.0), margin=2.0)   # the ego vehicle and a clearance around it
    objects: List[Tuple[str, Tuple[float, ...]]] = []
    distract: List[Tuple[tuple, float, float]] = []

    cross = None
    if rng.random() < 0.35:
        cross = (rng.uniform(12, 45), rng.uniform(7, 12))   # cross-street position and width

    def in_cross(x, half=0.0):
        return cross is not None and abs(x - cross[0]) < cross[1] / 2 + 2 + half

    # buildings, fences and hedges along both sides
    open_side = {}
    for side in (-1, 1):
        kerb = edge[side] + sidewalk
        open_side[side] = rng.random() < 0.3
        x = rng.uniform(-70, -50)
        while x < 100:
            length = rng.uniform(8, 40)
            xc = x + length / 2
            kind = rng.random()
            if open_side[side]:
                kind = 0.9 + 0.1 * kind     # open area: only fences / hedges
            if not in_cross(xc, length / 2):
                if kind < 0.75:
                    depth, height = rng.uniform(6, 12), rng.uniform(4, 15)
                    yc = side * (kerb + rng.uniform(0, 3) + depth / 2)
                    geom = _box_part(xc, yc, 0, height, length, depth)                   # building
                    albedo, porosity = rng.uniform(0.2, 0.6), 0.0
                elif kind < 0.9:
                    yc = side * (kerb + 0.3)
                    geom = _box_part(xc, yc, 0, rng.uniform(1, 2), length, 0.1)          # fence
                    albedo, porosity = rng.uniform(0.2, 0.6), 0.3
                else:
                    depth = rng.uniform(0.6, 1.2)
                    yc = side * (kerb + 0.2 + depth / 2)
                    geom = _box_part(xc, yc, 0, rng.uniform(0.8, 1.6), length, depth)    # hedge
                    albedo, porosity = rng.uniform(0.15, 0.3), 0.35
                if layout.try_add((xc, yc, geom[4], geom[5], 0.0), margin=0.2):
                    distract.append((geom, albedo, porosity))
            x += length + rng.uniform(0, 12)

    # poles and trees on the sidewalks
    for side in (-1, 1):
        x = rng.uniform(-40, -25)
        while x < 90:
            yc = side * (edge[side] + 0.4)
            r = rng.uniform(0.06, 0.15)
            if not in_cross(x) and layout.try_add((x, yc, 2 * r, 2 * r, 0.0), margin=0.2):
                height = rng.uniform(4, 9)
                distract.append((("cyl", x, yc, r, 0.0, height), rng.uniform(0.3, 0.7), 0.0))
                if rng.random() < 0.3:
                    distract.append((_box_part(x, yc, height - 1.0, height - 0.3, 0.1, 0.7), 0.8, 0.0))
            x += rng.uniform(12, 35)
        if rng.random() < 0.6:
            x = rng.uniform(-40, -25)
            ymid = edge[side] + sidewalk * 0.5 if not open_side[side] else edge[side] + rng.uniform(3, 15)
            while x < 90:
                yc = side * (ymid + rng.normal(0, 0.3 if not open_side[side] else 3))
                r = rng.uniform(0.1, 0.3)
                if not in_cross(x) and layout.try_add((x, yc, 2 * r, 2 * r, 0.0), margin=0.3):
                    trunk = rng.uniform(1.8, 3.5)
                    distract.append((("cyl", x, yc, r, 0.0, trunk), rng.uniform(0.2, 0.35), 0.0))
                    R = rng.uniform(1.2, 3.0)
                    distract.append((("sph", x, yc, trunk + 0.6 * R, R), rng.uniform(0.15, 0.3), 0.5))
                x += rng.uniform(7, 20)

    def car_class():
        return "Van" if rng.random() < 0.12 else "Car"

    def add_object(cls, x, y, yaw, margin):
        l, w, h = _sample_size(rng, cls)
        if layout.try_add((x, y, l, w, yaw), margin):
            objects.append((cls, (x, y, l, w, h, yaw)))
            return l
        return None

    # parked rows at the road edges
    for side in (-1, 1):
        if parking[side]:
            x = rng.uniform(-25, 8)
            while x < 60:
                cls = car_class()
                l = LABEL_CLASSES[cls][0][0]
                if rng.random() < 0.75 and not in_cross(x):
                    yaw = (0.0 if rng.random() < 0.6 else math.pi) + rng.normal(0, 0.04)
                    w = LABEL_CLASSES[cls][0][1]
                    got = add_object(cls, x + l / 2, side * (edge[side] - w / 2 - 0.25), yaw, 0.3)
                    l = got or l
                x += l + rng.uniform(0.6, 6.0)
    # moving traffic in the lanes
    for _ in range(int(rng.integers(1, 7))):
        k = int(rng.integers(n_lanes))
        lane = float(lanes[k])
        yaw = (0.0 if forward[k] else math.pi) + rng.normal(0, 0.03)
        add_object(car_class(), rng.uniform(-35, 60), lane + rng.normal(0, 0.2), yaw, 1.0)
    # cross traffic and parking lots
    if cross is not None:
        for _ in range(int(rng.integers(0, 4))):
            side = rng.choice([-1, 1])
            far = rng.choice([-1, 1])
            add_object(car_class(), cross[0] + side * cross[1] / 4, far * rng.uniform(edge[far] + 2, 40),
                       side * math.pi / 2 + rng.normal(0, 0.03), 1.0)
    for side in (-1, 1):
        if open_side[side] and rng.random() < 0.6:
            y_row = side * (edge[side] + sidewalk + rng.uniform(3, 8))
            x = rng.uniform(0, 15)
            for _ in range(int(rng.integers(2, 9))):
                if rng.random() < 0.8:
                    add_object(car_class(), x, y_row, math.pi / 2 * rng.choice([-1, 1]) + rng.normal(0, 0.08), 0.3)
                x += rng.uniform(2.5, 3.2)
            for _ in range(int(rng.integers(0, 4))):
                add_object(car_class(), rng.uniform(0, 45), side * rng.uniform(edge[side] + sidewalk + 2, 35),
                           rng.uniform(-math.pi, math.pi), 0.4)
    # pedestrians: sidewalks, some crossing, some in groups
    for _ in range(min(8, int(rng.poisson(2.2)))):
        side = rng.choice([-1, 1])
        if rng.random() < 0.2:
            x, y = rng.uniform(5, 35), rng.uniform(-edge[-1], edge[1])
        else:
            x, y = rng.uniform(-10, 50), side * (edge[side] + rng.uniform(0.5, sidewalk - 0.3))
        if add_object("Pedestrian", x, y, rng.uniform(-math.pi, math.pi), 0.3) and rng.random() < 0.3:
            for _ in range(int(rng.integers(1, 4))):
                add_object("Pedestrian", x + rng.normal(0, 1.0), y + rng.normal(0, 0.7), rng.uniform(-math.pi, math.pi), 0.15)
    # cyclists near the road edge
    for _ in range(min(4, int(rng.poisson(0.9)))):
        side = rng.choice([-1, 1])
        yaw = (0.0 if side < 0 else math.pi) + rng.normal(0, 0.1)
        if rng.random() < 0.25:
            yaw = rng.uniform(-math.pi, math.pi)
        add_object("Cyclist", rng.uniform(-10, 50), side * (travel - rng.uniform(0.4, 1.0)), yaw, 0.4)
    # clutter: bins, boxes, bollards on the sidewalks
    for _ in range(int(rng.integers(0, 6))):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-20, 60), side * (edge[side] + rng.uniform(0.3, sidewalk))
        l, w, h = rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.0), rng.uniform(0.5, 1.3)
        if layout.try_add((x, y, l, w, 0.0), margin=0.2):
            distract.append((_box_part(x, y, 0.0, h, l, w), rng.uniform(0.1, 0.6), 0.0))
    return objects, distract, road


def _road_to_lidar(x, y, road):
    c, s = math.cos(road["heading"]), math.sin(road["heading"])
    y = y - road["y_ego"]
    return c * x - s * y, s * x + c * y


def _transform_geom(geom, road):
    x, y = _road_to_lidar(geom[1], geom[2], road)
    if geom[0] == "box":
        return ("box", x, y, *geom[3:7], geom[7] + road["heading"])
    return (geom[0], x, y, *geom[3:])


def _ground_albedo(points, road, rng):
    """Albedo of ground hits: asphalt, lane markings, pavement beyond the road."""
    c, s = math.cos(road["heading"]), math.sin(road["heading"])
    X = c * points[:, 0] + s * points[:, 1]
    Y = -s * points[:, 0] + c * points[:, 1] + road["y_ego"]
    lo, hi = road["edges"]
    alb = np.where((Y > lo) & (Y < hi), road["asphalt"], road["pavement"])
    lines = np.abs(np.abs(Y) - (road["travel"] - 0.15)) < 0.07
    lanes = road["lanes"]
    for b in (lanes[:-1] + lanes[1:]) / 2:
        lines |= (np.abs(Y - b) < 0.07) & (np.mod(X, 9.0) < 3.0)
    alb = np.where(lines, 0.7, alb)
    return alb * rng.uniform(0.8, 1.2, len(alb))


# --------------------------------------------------------------------------------------------
# frames


def simulate_frame(seed: Union[int, Sequence[int]] = 0, sensor: Optional[Sensor] = None) -> dict:
    """Simulate one KITTI-like frame, a pure function of ``seed`` (an int or a sequence of ints).

    Returns a dict:

    ``points`` float32 ``[N, 4]`` (x, y, z, reflectance) in the LiDAR frame (360 deg scan);
    ``annotation``: the KITTI label dict (:func:`pointenet.data.kitti_label.read_label` format) of
    the objects in the camera view, DontCare regions last; ``calib`` (:func:`default_calibration`);
    ``image_size`` ``(375, 1242)``; ``gt_boxes`` float64 ``[M, 7]`` LiDAR boxes and ``gt_names``
    ``[M]`` of the annotation's non-DontCare rows (same order); ``gt_num_points`` int ``[M]``:
    LiDAR points on each of those objects.
    """
    sensor = sensor or Sensor()
    rng = np.random.default_rng(seed)
    objects, distract, road = _generate_scene(rng)
    ground_z = -sensor.height
    prims: List[_Prim] = []
    boxes = np.zeros((len(objects), 7))
    for i, (cls, (x, y, l, w, h, yaw)) in enumerate(objects):
        lx, ly = _road_to_lidar(x, y, road)
        box = (lx, ly, ground_z + h / 2, l, w, h, float(wrap_angle(yaw + road["heading"])))
        boxes[i] = box
        if cls in ("Car", "Van"):
            parts = _car_parts(l, w, h, rng, van=cls == "Van")
        elif cls == "Pedestrian":
            parts = _pedestrian_parts(l, w, h, rng)
        else:
            parts = _cyclist_parts(l, w, h, rng)
        prims += _place_parts(parts, box, ground_z, i)
    for geom, albedo, porosity in distract:
        g = _transform_geom(geom, road)
        if g[0] == "box":
            g = ("box", g[1], g[2], ground_z + g[3], *g[4:])
            prims.append(_Prim("box", g[1:], -1, albedo, porosity))
        elif g[0] == "cyl":
            prims.append(_Prim("cyl", (g[1], g[2], g[3], ground_z + g[4], ground_z + g[5]), -1, albedo, porosity))
        else:
            prims.append(_Prim("sph", (g[1], g[2], ground_z + g[3], g[4]), -1, albedo, porosity))

    caster = _Caster(sensor, phase=rng.uniform(0, 2 * math.pi / sensor.num_azimuths))
    reached = caster.cast(prims, rng)

    # points: nearest hits within range, range noise, reflectance, dropout
    t = caster.t.ravel()
    valid = np.isfinite(t) & (t < sensor.max_range)
    idx = np.flatnonzero(valid)
    prim_of = caster.prim.ravel()[idx]
    rng_t = t[idx] + rng.normal(0, sensor.range_noise, idx.size)
    pts = caster.dirs.reshape(-1, 3)[idx] * rng_t[:, None]
    albedo = np.array([p.albedo for p in prims] + [0.0])[prim_of]      # index -1 -> ground (set below)
    ground = prim_of < 0
    albedo[ground] = _ground_albedo(pts[ground], road, rng)
    refl = albedo * (0.3 + 0.7 * caster.cos.ravel()[idx]) + rng.normal(0, sensor.reflectance_noise, idx.size)
    refl = np.clip(refl, 0.0, 1.0)
    p_drop = sensor.dropout + sensor.far_dropout * (rng_t / sensor.max_range) ** 2 * (1 - refl)
    keep = rng.random(idx.size) >= p_drop
    owner_table = np.array([p.owner for p in prims] + [-1])
    owner = owner_table[prim_of][keep]
    points = np.concatenate([pts[keep], refl[keep, None]], 1).astype(np.float32)

    # labels
    calib = default_calibration()
    n_obj = len(objects)
    counts = np.bincount(owner[owner >= 0], minlength=n_obj) if n_obj else np.zeros(0, np.int64)
    final_owner = owner_table[caster.prim.ravel()]
    occlusion = np.full(n_obj, 3, dtype=np.int64)
    for i in range(n_obj):
        if i in reached:
            rays = np.unique(np.concatenate(reached[i]))
            if rays.size >= _MIN_RAYS_KNOWN:
                blocked = 1.0 - np.mean(final_owner[rays] == i)
                occlusion[i] = 0 if blocked < 0.15 else 1 if blocked < 0.5 else 2
    ann, keep_rows = _annotate(objects, boxes, counts, occlusion, calib)
    gt = [i for i in keep_rows if i >= 0]
    return {"points": points, "annotation": ann, "calib": calib, "image_size": IMAGE_SIZE,
            "gt_boxes": boxes[gt].reshape(-1, 7), "gt_names": np.array([objects[i][0] for i in gt], dtype=object),
            "gt_num_points": counts[gt].astype(np.int64)}


def _annotate(objects, boxes, counts, occlusion, calib):
    """Annotation rows for the objects in the camera view; returns (annotation, object index per row or -1)."""
    height, width = IMAGE_SIZE
    if not len(objects):
        return empty_annotation(0), []
    full = boxes_to_image_bbox(boxes, calib, None)
    clipped = boxes_to_image_bbox(boxes, calib, IMAGE_SIZE)
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    area_full = (full[:, 2] - full[:, 0]) * (full[:, 3] - full[:, 1])
    area_clip = (clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])
    in_view = (loc[:, 2] > 0) & (area_clip > 0) & (area_full > 0)
    labelled, dontcare = [], []
    for i in np.flatnonzero(in_view)[np.argsort(loc[in_view, 2], kind="stable")]:
        (labelled if counts[i] >= MIN_POINTS else dontcare).append(int(i))
    rows = labelled + dontcare
    ann = empty_annotation(len(rows))
    for r, i in enumerate(rows):
        ann["bbox"][r] = clipped[i]
        if r < len(labelled):
            ann["name"][r] = objects[i][0]
            ann["truncated"][r] = float(np.clip(1.0 - area_clip[i] / area_full[i], 0.0, 1.0))
            ann["occluded"][r] = occlusion[i]
            ann["alpha"][r] = observation_angle(loc[i:i + 1], ry[i:i + 1])[0]
            ann["dimensions"][r], ann["location"][r], ann["rotation_y"][r] = dims[i], loc[i], ry[i]
        else:
            ann["name"][r] = "DontCare"
            ann["truncated"][r], ann["occluded"][r], ann["alpha"][r] = -1.0, -1, -10.0
            ann["dimensions"][r], ann["location"][r], ann["rotation_y"][r] = -1.0, -1000.0, -10.0
    return ann, labelled + [-1] * len(dontcare)


def write_simulated_kitti(root: PathLike, n_frames: int, seed: int = 0, val_fraction: float = 0.2,
                          overwrite: bool = False, sensor: Optional[Sensor] = None) -> dict:
    """Simulate ``n_frames`` frames into a KITTI object-detection tree under ``root``.

    Writes ``ROOT/training/{velodyne/*.bin, label_2/*.txt, calib/*.txt, image_2/*.png}`` (the
    images are black, of the calibration's size) and ``ROOT/ImageSets/{train,val,trainval}.txt``
    (``round(n_frames * val_fraction)`` frames, chosen at random by ``seed``, go to ``val``).
    Frame ``i`` (id ``f"{i:06d}"``) is ``simulate_frame((seed, i))``.  Refuses to write into a
    ``ROOT/training`` that already holds files unless ``overwrite``.

    Returns a summary dict: ``root``, ``frames``, ``train``, ``val``, ``objects`` (count per
    class), ``points_per_frame`` (mean), ``seconds``, ``frames_per_minute``.
    """
    root = Path(root)
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    training = root / "training"
    if training.is_dir() and any(training.iterdir()) and not overwrite:
        raise ValueError(f"{training}: already holds files; choose an empty folder or overwrite (--overwrite)")
    dirs = {k: training / k for k in ("velodyne", "label_2", "calib", "image_2")}
    for d in [*dirs.values(), root / "ImageSets"]:
        d.mkdir(parents=True, exist_ok=True)
    png = blank_png(*IMAGE_SIZE)
    start = time.perf_counter()
    objects: Dict[str, int] = {}
    n_points = 0
    ids = [f"{i:06d}" for i in range(int(n_frames))]
    for i, fid in enumerate(ids):
        frame = simulate_frame((int(seed), i), sensor)
        frame["points"].astype("<f4").tofile(dirs["velodyne"] / f"{fid}.bin")
        write_label(dirs["label_2"] / f"{fid}.txt", frame["annotation"], with_score=False)
        frame["calib"].save(dirs["calib"] / f"{fid}.txt")
        (dirs["image_2"] / f"{fid}.png").write_bytes(png)
        for name in frame["annotation"]["name"]:
            objects[name] = objects.get(name, 0) + 1
        n_points += len(frame["points"])
    seconds = time.perf_counter() - start
    n_val = int(round(len(ids) * val_fraction))
    val = set(np.random.default_rng([int(seed), 2 ** 31]).permutation(len(ids))[:n_val].tolist())
    splits = {"train": [f for i, f in enumerate(ids) if i not in val],
              "val": [f for i, f in enumerate(ids) if i in val], "trainval": ids}
    for name, frame_ids in splits.items():
        (root / "ImageSets" / f"{name}.txt").write_text("".join(f + "\n" for f in frame_ids), encoding="ascii")
    return {"root": str(root), "frames": len(ids), "train": len(splits["train"]), "val": len(splits["val"]),
            "objects": dict(sorted(objects.items())), "points_per_frame": n_points / len(ids),
            "seconds": round(seconds, 3), "frames_per_minute": round(60 * len(ids) / max(seconds, 1e-9), 1)}
