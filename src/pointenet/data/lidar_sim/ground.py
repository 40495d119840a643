"""The ground of a simulated street: a smooth height field, and the rays' hits on it.

In the road frame (X along the road, Y to the left, :mod:`~.street`) the ground's height is

    g(X, Y) = curvature X^2 / 2                        a vertical curve (crest or sag) along the road
              - camber (sqrt(Y^2 + crown^2) - crown)   the road's crown: it falls to both kerbs
              + (camber + rise) softplus(|Y| - kerb)   the sidewalks rise towards the frontage ...
              - rise softplus(|Y| - kerb - width)      ... and the ground is level beyond them
              + sum_k A_k cos(u_k . (X, Y) + phase_k)   gentle undulations (wavelengths of 20-80 m)

The ego vehicle stands on this ground, so its LiDAR frame is tilted with the ground under it: the
height in the LiDAR frame is ``-sensor height + g - (g's tangent plane at the ego)``, flat and level
right under the sensor and drifting away from the plane ``z = -height`` with distance: over the
area 0-60 m ahead and 30 m to either side it spans 0.2-2.4 m of height (1 m on average), with
slopes of up to 6 %, and the bottoms of the labelled boxes spread by 0.25 m (std) about
``z = -1.78`` (``scripts/sim_statistics.py``, 300 frames). A :class:`Ground` with every term zero
is the flat plane of the first simulator.
"""

from __future__ import annotations

import math

import numpy as np


def _softplus(u, width: float):
    """A smooth ``max(u, 0)`` of ``width``, and its derivative."""
    return width * np.logaddexp(0.0, u / width), 0.5 * (1.0 + np.tanh(0.5 * u / width))


class Ground:
    """The street's ground in the LiDAR frame (see the module docstring).

    ``heading`` and ``y_ego``: the road frame's pose (:func:`~.street.road_to_lidar`); ``kerbs``:
    ``|Y|`` of the right and left kerbs; ``rise`` the sidewalks' slope and ``width`` their width;
    ``waves``: ``[(amplitude, u_X, u_Y, phase)]``.
    """

    KERB_WIDTH = 0.4        # metres over which a change of slope across the road sets in

    def __init__(self, sensor_height: float = 1.73, heading: float = 0.0, y_ego: float = 0.0,
                 curvature: float = 0.0, camber: float = 0.0, crown: float = 2.0,
                 kerbs: tuple[float, float] = (math.inf, math.inf), rise: float = 0.0, width: float = 3.0,
                 waves=()):
        self.sensor_height, self.heading, self.y_ego = float(sensor_height), float(heading), float(y_ego)
        self.curvature, self.camber, self.crown = float(curvature), float(camber), float(crown)
        self.rise, self.width = float(rise), float(width)
        self.kerbs = tuple(float(k) for k in kerbs)
        self.waves = np.asarray(waves, dtype=np.float64).reshape(-1, 4)
        self.flat = self.curvature == 0 and self.camber == 0 and self.rise == 0 and not len(self.waves)
        self._table = None
        g0, gx0, gy0 = self._road(np.zeros(1), np.full(1, self.y_ego))
        self._g0, self._gx0, self._gy0 = float(g0[0]), float(gx0[0]), float(gy0[0])

    @classmethod
    def random(cls, rng: np.random.Generator, road: dict, sensor_height: float = 1.73) -> Ground:
        """A street's ground: a vertical curve of radius >= 2 km (typically 5 km and more; one
        street in six has none), a camber of 0.5-2.5 %, sidewalks rising at 0-2 %, two or three
        undulations of 2-6 cm. ``road``: :class:`~.street.Street`'s road parameters."""
        curvature = 0.0 if rng.random() < 1 / 6 else float(np.clip(rng.normal(0.0, 2e-4), -5e-4, 5e-4))
        camber = rng.uniform(0.005, 0.025)
        rise = rng.uniform(0.0, 0.02)
        waves = []
        for _ in range(int(rng.integers(2, 4))):
            amp, wavelength, direction = rng.uniform(0.02, 0.06), rng.uniform(20.0, 80.0), rng.uniform(0, math.pi)
            k = 2 * math.pi / wavelength
            waves.append((amp, k * math.cos(direction), k * math.sin(direction), rng.uniform(0, 2 * math.pi)))
        lo, hi = road["edges"]
        return cls(sensor_height, road["heading"], road["y_ego"], curvature, camber, 2.0, (-lo, hi), rise,
                   road["sidewalk"], waves)

    def _lateral_exact(self, Y):
        """The across-the-road part of ``g`` (crown, sidewalks) and its derivative at ``Y``."""
        root = np.sqrt(Y * Y + self.crown ** 2)
        g = -self.camber * (root - self.crown)
        gy = -self.camber * Y / root
        for side, kerb in zip((-1.0, 1.0), self.kerbs):
            if not math.isfinite(kerb):
                continue
            for start, slope in ((kerb, self.camber + self.rise), (kerb + self.width, -self.rise)):
                if slope:
                    sp, dsp = _softplus(side * Y - start, self.KERB_WIDTH)
                    g = g + slope * sp
                    gy = gy + slope * side * dsp
        return g, gy

    def _lateral(self, Y, grad: bool = True):
        """:meth:`_lateral_exact` interpolated in a table of 2 cm steps (|Y| <= 250 m; beyond: its ends)."""
        step, half = 0.02, 250.0
        if self._table is None:
            grid = np.arange(-half, half + step / 2, step)
            self._table = self._lateral_exact(grid)
        g, gy = self._table
        u = np.clip((np.asarray(Y, dtype=np.float64) + half) / step, 0.0, len(g) - 1.000001)
        i = u.astype(np.int64)
        f = u - i
        g0 = g[i]
        return g0 + f * (g[i + 1] - g0), (gy[i] + f * (gy[i + 1] - gy[i]) if grad else None)

    def _road(self, X, Y, grad: bool = True):
        """Road-frame height ``g`` and its gradient ``(dg/dX, dg/dY)`` (None unless ``grad``) at
        road positions ``X, Y``."""
        X, Y = np.asarray(X, dtype=np.float64), np.asarray(Y, dtype=np.float64)
        g, gy = self._lateral(Y, grad)
        g += (0.5 * self.curvature) * X * X
        gx = self.curvature * X if grad else None
        for amp, ux, uy, phase in self.waves:
            arg = ux * X
            arg += uy * Y
            arg += phase
            g += amp * np.cos(arg)
            if grad:
                s = -amp * np.sin(arg)
                gx += s * ux
                gy += s * uy
        return g, gx, gy

    def _to_road(self, x, y):
        c, s = math.cos(self.heading), math.sin(self.heading)
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        return c * x + s * y, -s * x + c * y + self.y_ego

    def height_and_gradient(self, x, y):
        """LiDAR-frame ground height ``z`` at ``(x, y)`` and its gradient ``(dz/dx, dz/dy)``."""
        if self.flat:
            z = np.full(np.broadcast(np.asarray(x), np.asarray(y)).shape, -self.sensor_height)
            return z, np.zeros_like(z), np.zeros_like(z)
        return self._lidar(x, y, True)

    def _lidar(self, x, y, grad: bool):
        X, Y = self._to_road(x, y)
        g, gx, gy = self._road(X, Y, grad)
        z = g - (self.sensor_height + self._g0) - self._gx0 * X - self._gy0 * (Y - self.y_ego)
        if not grad:
            return z, None, None
        dX, dY = gx - self._gx0, gy - self._gy0
        c, s = math.cos(self.heading), math.sin(self.heading)
        return z, c * dX - s * dY, s * dX + c * dY

    def height(self, x, y):
        """LiDAR-frame ground height at ``(x, y)`` (arrays broadcast)."""
        if self.flat:
            return self.height_and_gradient(x, y)[0]
        return self._lidar(x, y, False)[0]

    def footprint_min(self, x, y, l, w, yaw, n: int = 5) -> float:
        """The lowest ground height under a ``l x w`` footprint centred at ``(x, y)`` (LiDAR frame)."""
        u, v = np.meshgrid(np.linspace(-0.5, 0.5, n) * l, np.linspace(-0.5, 0.5, 3) * w)
        c, s = math.cos(yaw), math.sin(yaw)
        return float(self.height(x + c * u - s * v, y + s * u + c * v).min())


#: At most this many Newton steps of :func:`ground_hits` from the bracketed first guess; a ray
#: whose last step moved it less than ``NEWTON_TOL`` metres takes no more.
NEWTON_STEPS = 3
NEWTON_TOL = 0.01


def _profile_radii(max_range: float) -> np.ndarray:
    """Planar ranges (m) of the profile on which :func:`ground_hits` brackets each ray's first hit."""
    return np.concatenate([np.arange(1.0, 30.0, 1.0), np.arange(30.0, max_range + 2.0, 2.0)])


def ground_hits(ground: Ground, dirs: np.ndarray, el: np.ndarray, az_centre: np.ndarray, max_range: float):
    """First hits of rays ``dirs [B, A, 3]`` (beam elevations ``el [B]``, azimuth columns centred
    on ``az_centre [A]``) on the ground: ``(t [B, A], |cos incidence| [B, A])``, ``t = inf`` for none.

    The flat ground is hit at ``t = -height / dz``. Otherwise the ground's elevation angle seen
    from the sensor is tabulated along each azimuth column; its running maximum is monotone, so
    the first sample the ray's elevation does not exceed brackets the first hit (one
    ``searchsorted`` for all rays), which Newton steps along the ray itself then refine
    (:data:`NEWTON_STEPS`, :data:`NEWTON_TOL`).
    """
    dz = dirs[..., 2]
    if ground.flat:
        with np.errstate(divide="ignore"):
            t = np.where(dz < 0, -ground.sensor_height / dz, np.inf)
        return t, np.abs(dz).copy()
    n_b, n_a = dz.shape
    r = _profile_radii(max_range)
    K = len(r)
    X = r[None, :] * np.cos(az_centre)[:, None]
    Y = r[None, :] * np.sin(az_centre)[:, None]
    Z = ground.height(X, Y)                                                # [A, K]
    run = np.maximum.accumulate(np.arctan2(Z, r[None, :]), axis=1)         # in [-pi/2, pi/2]
    offset = 4.0 * np.arange(n_a)                                          # rows kept apart: 4 > pi
    q = el[:, None] + offset[None, :]
    k = np.searchsorted((run + offset[:, None]).ravel(), q.ravel(), "left").reshape(n_b, n_a)
    k = k - K * np.arange(n_a)[None, :]
    hit = k < K
    t = np.full((n_b, n_a), np.inf)
    cos = np.abs(dz).copy()
    if not hit.any():
        return t, cos
    b_idx, a_idx = np.nonzero(hit)
    k1 = np.maximum(k[hit], 1)
    k0 = k1 - 1
    tan_el = np.tan(el[b_idx])
    f0 = r[k0] * tan_el - Z[a_idx, k0]
    f1 = r[k1] * tan_el - Z[a_idx, k1]
    den = f0 - f1
    frac = np.clip(np.where(np.abs(den) > 1e-12, f0 / np.where(den == 0, 1, den), 0.5), 0.0, 1.0)
    rho = r[k0] + (r[k1] - r[k0]) * frac
    d = dirs[b_idx, a_idx]
    ce = np.hypot(d[:, 0], d[:, 1])
    ux, uy = d[:, 0] / ce, d[:, 1] / ce
    lo, hi = r[k0] - 2.0, r[k1] + 2.0
    gx, gy = np.zeros_like(rho), np.zeros_like(rho)
    todo = np.arange(len(rho))
    for _ in range(NEWTON_STEPS):    # the last step's gradient (mm away) gives the incidence
        rj, uxj, uyj, tj = rho[todo], ux[todo], uy[todo], tan_el[todo]
        z, gxj, gyj = ground.height_and_gradient(rj * uxj, rj * uyj)
        fp = tj - (gxj * uxj + gyj * uyj)
        fp = np.where(np.abs(fp) < 1e-4, np.copysign(1e-4, fp), fp)
        new = np.clip(rj - (rj * tj - z) / fp, lo[todo], hi[todo])
        rho[todo], gx[todo], gy[todo] = new, gxj, gyj
        todo = todo[np.abs(new - rj) > NEWTON_TOL]       # converged (quadratically): no further step
        if not todo.size:
            break
    t[b_idx, a_idx] = rho / ce
    cos[b_idx, a_idx] = np.abs(-gx * d[:, 0] - gy * d[:, 1] + d[:, 2]) / np.sqrt(gx * gx + gy * gy + 1.0)
    return t, cos
