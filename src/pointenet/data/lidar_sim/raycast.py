"""Analytic ray casting of the spinning LiDAR: nearest hit per ray on the (beam x azimuth) grid.

Rays leave the sensor's origin; each primitive is intersected only with the rays of its angular
window (its bounding circle's azimuth span and its z range's elevation span), in vectorised numpy.
The ground (:class:`~.ground.Ground`; default the plane ``z = -height``) gives every ray its first
candidate hit (:func:`~.ground.ground_hits`).
"""

from __future__ import annotations

import math

import numpy as np

from .ground import Ground, ground_hits
from .sensor import Sensor
from .shapes import Primitive


def _hit_box(d, p):
    """Rays ``d [n, 3]`` (unit, from the origin) against a box -> ``(t [n], |cos incidence| [n])``; no hit: inf."""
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
    """Rays ``d [n, 3]`` against a vertical cylinder (side and caps) -> ``(t [n], |cos incidence| [n])``."""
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
    """Rays ``d [n, 3]`` against a sphere -> ``(t [n], |cos incidence| [n])``."""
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


def _bounds(prim: Primitive):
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


class Caster:
    """Nearest-hit ray casting on the sensor's (beam x azimuth) grid.

    After :meth:`cast`, per ray: ``dirs [beams, azimuths, 3]`` its unit direction, ``t`` the
    distance of its nearest hit (inf: none), ``cos`` the cosine of incidence there and ``prim`` the
    index of the primitive hit (-1: the ground or nothing). ``ground``: the frame's ground (default
    the flat plane ``z = -sensor.height``).
    """

    def __init__(self, sensor: Sensor, phase: float, ground: Ground | None = None):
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
        self.ground = ground or Ground(sensor.height)
        centre = self.az0 + (np.arange(self.n_az) + offsets.mean()) * self.res
        tg, self.cos = ground_hits(self.ground, self.dirs, el, centre, sensor.max_range)
        self.t = tg
        self.prim = np.full(tg.shape, -1, dtype=np.int32)  # -1: ground or nothing

    def window(self, prim: Primitive):
        """The rays that can reach ``prim``: ``(first beam, end beam, azimuth indices)``."""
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

    def cast(self, prims: list[Primitive], rng) -> dict[int, list[np.ndarray]]:
        """Cast every primitive; returns, per owner >= 0, the flat indices of the rays its shape stops."""
        reached: dict[int, list[np.ndarray]] = {}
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
