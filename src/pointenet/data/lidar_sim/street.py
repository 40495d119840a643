"""Procedural street layout, in a road frame: X along the road, Y to the left, road centre Y = 0.

A street has 2-4 travel lanes (right-hand traffic), parking strips, sidewalks and sometimes a
cross street; along both sides stand buildings, fences or hedges (open areas: only fences and
hedges, sometimes a parking lot behind), poles and trees. Labelled objects are parked rows, moving
and cross traffic, pedestrians (some crossing, some in groups) and cyclists near the kerb; clutter
(bins, boxes, bollards) stands on the sidewalks. Footprints never overlap (:class:`Layout`).

Every draw comes from one generator in a fixed order, so a street is a pure function of its seed.
"""

from __future__ import annotations

import math

import numpy as np

from .shapes import LABEL_CLASSES, Primitive, box_part, sample_size


class Layout:
    """Non-overlapping BEV footprints, tested with a radius pre-check and exact :func:`bev_iou`."""

    def __init__(self):
        self.boxes: list[tuple[float, ...]] = []   # (x, y, l, w, yaw) road frame, already inflated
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

        from ...ops.boxes import bev_iou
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


class Street:
    """A street being laid out: the road's dimensions, the footprints taken, and what stands there.

    ``objects`` are the labelled objects ``(cls, (X, Y, l, w, h, yaw))``; ``distract`` the
    distractor primitives ``(geom, albedo, porosity)`` with z from the ground; ``road`` the
    parameters of the ground's markings and of the ego pose (:func:`road_to_lidar`).
    """

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.n_lanes = int(rng.choice([2, 2, 3, 4]))
        lane_w = rng.uniform(3.0, 3.7)
        self.travel = self.n_lanes * lane_w / 2                  # half width of the travel lanes
        self.parking = {side: rng.random() < 0.65 for side in (-1, 1)}
        self.edge = {side: self.travel + 2.3 * self.parking[side] for side in (-1, 1)}   # |Y| of each kerb
        self.lanes = -self.travel + (np.arange(self.n_lanes) + 0.5) * lane_w
        self.forward = np.arange(self.n_lanes) < self.n_lanes / 2      # right-hand traffic: right lanes go +X
        y_ego = float(rng.choice(self.lanes[self.forward])) + rng.normal(0, 0.2)
        self.sidewalk = rng.uniform(2.0, 5.0)
        self.road = {"edges": (-self.edge[-1], self.edge[1]), "travel": self.travel, "y_ego": y_ego,
                     "heading": rng.uniform(-0.12, 0.12), "lanes": self.lanes, "asphalt": rng.uniform(0.1, 0.2),
                     "pavement": rng.uniform(0.22, 0.4)}
        self.layout = Layout()
        self.layout.add((-0.9, y_ego, 4.6, 2.0, 0.0), margin=2.0)   # the ego vehicle and a clearance around it
        self.objects: list[tuple[str, tuple[float, ...]]] = []
        self.distract: list[tuple[tuple, float, float]] = []
        self.open_side: dict[int, bool] = {}
        self.cross = None                                            # cross-street position and width
        if rng.random() < 0.35:
            self.cross = (rng.uniform(12, 45), rng.uniform(7, 12))

    def in_cross(self, x, half=0.0) -> bool:
        """Whether road position ``x`` (widened by ``half``) lies in the cross street or its margin."""
        return self.cross is not None and abs(x - self.cross[0]) < self.cross[1] / 2 + 2 + half

    def car_class(self) -> str:
        return "Van" if self.rng.random() < 0.12 else "Car"

    def add_object(self, cls, x, y, yaw, margin):
        """Place an object of a freshly drawn size where its footprint is free; its length, or None."""
        l, w, h = sample_size(self.rng, cls)
        if self.layout.try_add((x, y, l, w, yaw), margin):
            self.objects.append((cls, (x, y, l, w, h, yaw)))
            return l
        return None


def generate_street(rng: np.random.Generator):
    """Labelled objects ``[(cls, (X, Y, l, w, h, yaw))]`` and distractor primitives (road frame).

    Returns ``(objects, distractors, road)`` where ``distractors`` are ``(geom, albedo, porosity)``
    with z measured from the ground, and ``road`` the parameters of the ground's markings.
    """
    st = Street(rng)
    for side in (-1, 1):
        _add_frontage(st, side)
    for side in (-1, 1):
        _add_poles(st, side)
        if rng.random() < 0.6:
            _add_trees(st, side)
    for side in (-1, 1):
        if st.parking[side]:
            _add_parked_row(st, side)
    _add_moving_traffic(st)
    if st.cross is not None:
        _add_cross_traffic(st)
    for side in (-1, 1):
        if st.open_side[side] and rng.random() < 0.6:
            _add_parking_lot(st, side)
    _add_pedestrians(st)
    _add_cyclists(st)
    _add_clutter(st)
    return st.objects, st.distract, st.road


# ----------------------------------------------------------------- what stands along the road


def _add_frontage(st: Street, side: int) -> None:
    """Buildings, fences and hedges along one side, in segments, none in the cross street."""
    rng = st.rng
    kerb = st.edge[side] + st.sidewalk
    st.open_side[side] = rng.random() < 0.3
    x = rng.uniform(-70, -50)
    while x < 100:
        length = rng.uniform(8, 40)
        xc = x + length / 2
        kind = rng.random()
        if st.open_side[side]:
            kind = 0.9 + 0.1 * kind     # open area: only fences / hedges
        if not st.in_cross(xc, length / 2):
            geom, yc, albedo, porosity = _frontage_segment(rng, kind, side, kerb, xc, length)
            if st.layout.try_add((xc, yc, geom[4], geom[5], 0.0), margin=0.2):
                st.distract.append((geom, albedo, porosity))
        x += length + rng.uniform(0, 12)


def _frontage_segment(rng, kind: float, side: int, kerb: float, xc: float, length: float):
    """A building (``kind < 0.75``), fence (``< 0.9``) or hedge: ``(geom, Y centre, albedo, porosity)``."""
    if kind < 0.75:
        depth, height = rng.uniform(6, 12), rng.uniform(4, 15)
        yc = side * (kerb + rng.uniform(0, 3) + depth / 2)
        return box_part(xc, yc, 0, height, length, depth), yc, rng.uniform(0.2, 0.6), 0.0
    if kind < 0.9:
        yc = side * (kerb + 0.3)
        return box_part(xc, yc, 0, rng.uniform(1, 2), length, 0.1), yc, rng.uniform(0.2, 0.6), 0.3
    depth = rng.uniform(0.6, 1.2)
    yc = side * (kerb + 0.2 + depth / 2)
    return box_part(xc, yc, 0, rng.uniform(0.8, 1.6), length, depth), yc, rng.uniform(0.15, 0.3), 0.35


def _add_poles(st: Street, side: int) -> None:
    """Poles (some with a lamp arm) at the kerb of one side."""
    rng = st.rng
    x = rng.uniform(-40, -25)
    while x < 90:
        yc = side * (st.edge[side] + 0.4)
        r = rng.uniform(0.06, 0.15)
        if not st.in_cross(x) and st.layout.try_add((x, yc, 2 * r, 2 * r, 0.0), margin=0.2):
            height = rng.uniform(4, 9)
            st.distract.append((("cyl", x, yc, r, 0.0, height), rng.uniform(0.3, 0.7), 0.0))
            if rng.random() < 0.3:
                st.distract.append((box_part(x, yc, height - 1.0, height - 0.3, 0.1, 0.7), 0.8, 0.0))
        x += rng.uniform(12, 35)


def _add_trees(st: Street, side: int) -> None:
    """A row of trees (trunk and porous canopy) on the sidewalk, or scattered in an open area."""
    rng, open_side = st.rng, st.open_side[side]
    x = rng.uniform(-40, -25)
    ymid = st.edge[side] + st.sidewalk * 0.5 if not open_side else st.edge[side] + rng.uniform(3, 15)
    while x < 90:
        yc = side * (ymid + rng.normal(0, 0.3 if not open_side else 3))
        r = rng.uniform(0.1, 0.3)
        if not st.in_cross(x) and st.layout.try_add((x, yc, 2 * r, 2 * r, 0.0), margin=0.3):
            trunk = rng.uniform(1.8, 3.5)
            st.distract.append((("cyl", x, yc, r, 0.0, trunk), rng.uniform(0.2, 0.35), 0.0))
            R = rng.uniform(1.2, 3.0)
            st.distract.append((("sph", x, yc, trunk + 0.6 * R, R), rng.uniform(0.15, 0.3), 0.5))
        x += rng.uniform(7, 20)


def _add_clutter(st: Street) -> None:
    """Bins, boxes and bollards on the sidewalks."""
    rng = st.rng
    for _ in range(int(rng.integers(0, 6))):
        side = rng.choice([-1, 1])
        x, y = rng.uniform(-20, 60), side * (st.edge[side] + rng.uniform(0.3, st.sidewalk))
        l, w, h = rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.0), rng.uniform(0.5, 1.3)
        if st.layout.try_add((x, y, l, w, 0.0), margin=0.2):
            st.distract.append((box_part(x, y, 0.0, h, l, w), rng.uniform(0.1, 0.6), 0.0))


# --------------------------------------------------------------------------- labelled objects


def _add_parked_row(st: Street, side: int) -> None:
    """Cars and vans parked along the kerb of one side, with gaps, none in the cross street."""
    rng = st.rng
    x = rng.uniform(-25, 8)
    while x < 60:
        cls = st.car_class()
        l = LABEL_CLASSES[cls][0][0]
        if rng.random() < 0.75 and not st.in_cross(x):
            yaw = (0.0 if rng.random() < 0.6 else math.pi) + rng.normal(0, 0.04)
            w = LABEL_CLASSES[cls][0][1]
            got = st.add_object(cls, x + l / 2, side * (st.edge[side] - w / 2 - 0.25), yaw, 0.3)
            l = got or l
        x += l + rng.uniform(0.6, 6.0)


def _add_moving_traffic(st: Street) -> None:
    """One to six vehicles in the travel lanes, heading with their lane's traffic."""
    rng = st.rng
    for _ in range(int(rng.integers(1, 7))):
        k = int(rng.integers(st.n_lanes))
        lane = float(st.lanes[k])
        yaw = (0.0 if st.forward[k] else math.pi) + rng.normal(0, 0.03)
        st.add_object(st.car_class(), rng.uniform(-35, 60), lane + rng.normal(0, 0.2), yaw, 1.0)


def _add_cross_traffic(st: Street) -> None:
    """Up to three vehicles in the cross street, across the road."""
    rng, (x_cross, width) = st.rng, st.cross
    for _ in range(int(rng.integers(0, 4))):
        side = rng.choice([-1, 1])
        far = rng.choice([-1, 1])
        st.add_object(st.car_class(), x_cross + side * width / 4, far * rng.uniform(st.edge[far] + 2, 40),
                      side * math.pi / 2 + rng.normal(0, 0.03), 1.0)


def _add_parking_lot(st: Street, side: int) -> None:
    """An open area's parking lot: a row of cars side by side, and a few parked at random."""
    rng = st.rng
    y_row = side * (st.edge[side] + st.sidewalk + rng.uniform(3, 8))
    x = rng.uniform(0, 15)
    for _ in range(int(rng.integers(2, 9))):
        if rng.random() < 0.8:
            st.add_object(st.car_class(), x, y_row, math.pi / 2 * rng.choice([-1, 1]) + rng.normal(0, 0.08), 0.3)
        x += rng.uniform(2.5, 3.2)
    for _ in range(int(rng.integers(0, 4))):
        st.add_object(st.car_class(), rng.uniform(0, 45), side * rng.uniform(st.edge[side] + st.sidewalk + 2, 35),
                      rng.uniform(-math.pi, math.pi), 0.4)


def _add_pedestrians(st: Street) -> None:
    """Pedestrians on the sidewalks (one in five crossing the road), some with a group around them."""
    rng, edge = st.rng, st.edge
    for _ in range(min(8, int(rng.poisson(2.2)))):
        side = rng.choice([-1, 1])
        if rng.random() < 0.2:
            x, y = rng.uniform(5, 35), rng.uniform(-edge[-1], edge[1])
        else:
            x, y = rng.uniform(-10, 50), side * (edge[side] + rng.uniform(0.5, st.sidewalk - 0.3))
        if st.add_object("Pedestrian", x, y, rng.uniform(-math.pi, math.pi), 0.3) and rng.random() < 0.3:
            for _ in range(int(rng.integers(1, 4))):
                st.add_object("Pedestrian", x + rng.normal(0, 1.0), y + rng.normal(0, 0.7),
                              rng.uniform(-math.pi, math.pi), 0.15)


def _add_cyclists(st: Street) -> None:
    """Cyclists near the road edge, mostly riding with the traffic of their side."""
    rng = st.rng
    for _ in range(min(4, int(rng.poisson(0.9)))):
        side = rng.choice([-1, 1])
        yaw = (0.0 if side < 0 else math.pi) + rng.normal(0, 0.1)
        if rng.random() < 0.25:
            yaw = rng.uniform(-math.pi, math.pi)
        st.add_object("Cyclist", rng.uniform(-10, 50), side * (st.travel - rng.uniform(0.4, 1.0)), yaw, 0.4)


# ----------------------------------------------------- from the road frame to the LiDAR frame


def road_to_lidar(x, y, road):
    """Road-frame ``(X, Y)`` -> LiDAR-frame ``(x, y)`` (origin at the ego, rotated by the road's heading)."""
    c, s = math.cos(road["heading"]), math.sin(road["heading"])
    y = y - road["y_ego"]
    return c * x - s * y, s * x + c * y


def distractor_primitive(geom, albedo: float, porosity: float, road, ground_z: float) -> Primitive:
    """A distractor's road-frame geometry (z from the ground) as a LiDAR-frame primitive."""
    x, y = road_to_lidar(geom[1], geom[2], road)
    if geom[0] == "box":
        zc, l, w, h = geom[3:7]
        return Primitive("box", (x, y, ground_z + zc, l, w, h, geom[7] + road["heading"]), -1, albedo, porosity)
    if geom[0] == "cyl":
        r, z0, z1 = geom[3:]
        return Primitive("cyl", (x, y, r, ground_z + z0, ground_z + z1), -1, albedo, porosity)
    z, r = geom[3:]
    return Primitive("sph", (x, y, ground_z + z, r), -1, albedo, porosity)


def ground_albedo(points, road, rng):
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
