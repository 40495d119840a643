"""Procedural street layout, in a road frame: X along the road, Y to the left, road centre Y = 0.

A street has 2-4 travel lanes (right-hand traffic), parking strips (parallel, or angled bays),
sidewalks and sometimes a cross street; along both sides stand buildings, fences or hedges (open
areas: only fences and hedges, sometimes a parking lot behind), poles and trees. Labelled objects
are parked rows (a few cars pulling out), moving traffic (some changing lanes or turning), cross
traffic and cars turning at the crossing, pedestrians (any heading; some crossing, some in groups)
and cyclists (mostly riding near the kerb with the traffic, some on the sidewalk or crossing);
clutter (bins, boxes, bollards) stands on the sidewalks. Footprints never overlap (:class:`Layout`).
The ground is not flat (:class:`~.ground.Ground`: camber, sidewalks, a vertical curve, undulations);
everything stands on it.

Every draw comes from one generator in a fixed order, so a street is a pure function of its seed.
"""

from __future__ import annotations

import math

import numpy as np

from .ground import Ground
from .shapes import LABEL_CLASSES, Primitive, box_part, sample_size


#: Mean number of pedestrians (not counting the groups around some) and cyclists a street draws.
PEDESTRIANS_PER_STREET = 3.0
CYCLISTS_PER_STREET = 2.8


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
    parameters of the ground's markings and of the ego pose (:func:`road_to_lidar`), and the
    ground itself (``road["ground"]``, a :class:`~.ground.Ground`).
    """

    def __init__(self, rng: np.random.Generator, sensor_height: float = 1.73):
        self.rng = rng
        self.n_lanes = int(rng.choice([2, 2, 3, 4]))
        lane_w = rng.uniform(3.0, 3.7)
        self.travel = self.n_lanes * lane_w / 2                  # half width of the travel lanes
        self.parking = {side: rng.random() < 0.65 for side in (-1, 1)}
        self.angled = {side: self.parking[side] and rng.random() < 0.08 for side in (-1, 1)}   # angled bays
        self.edge = {side: self.travel + (5.0 if self.angled[side] else 2.3 * self.parking[side])
                     for side in (-1, 1)}                                                        # |Y| of each kerb
        self.lanes = -self.travel + (np.arange(self.n_lanes) + 0.5) * lane_w
        self.forward = np.arange(self.n_lanes) < self.n_lanes / 2      # right-hand traffic: right lanes go +X
        y_ego = float(rng.choice(self.lanes[self.forward])) + rng.normal(0, 0.2)
        self.sidewalk = rng.uniform(2.0, 5.0)
        self.road = {"edges": (-self.edge[-1], self.edge[1]), "travel": self.travel, "y_ego": y_ego,
                     "heading": rng.uniform(-0.12, 0.12), "lanes": self.lanes, "asphalt": rng.uniform(0.1, 0.2),
                     "pavement": rng.uniform(0.22, 0.4), "sidewalk": self.sidewalk}
        self.road["ground"] = Ground.random(rng, self.road, sensor_height)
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


def generate_street(rng: np.random.Generator, sensor_height: float = 1.73):
    """Labelled objects ``[(cls, (X, Y, l, w, h, yaw))]`` and distractor primitives (road frame).

    Returns ``(objects, distractors, road)`` where ``distractors`` are ``(geom, albedo, porosity)``
    with z measured from the ground, and ``road`` the parameters of the ground's markings and the
    ground (``road["ground"]``, for a sensor ``sensor_height`` above it).
    """
    st = Street(rng, sensor_height)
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
    """Cars and vans parked along the kerb of one side, with gaps, none in the cross street.

    Parallel parking: facing either way, a few degrees off the kerb (one car in twenty pulling out,
    8-25 degrees towards the lane); on a side with angled bays, a stretch of them (:func:`_add_angled_row`)."""
    rng = st.rng
    bays = _add_angled_row(st, side) if st.angled[side] else (math.inf, math.inf)
    with_traffic = 0.0 if side < 0 else math.pi
    x = rng.uniform(-25, 8)
    while x < 60:
        cls = st.car_class()
        l = LABEL_CLASSES[cls][0][0]
        if rng.random() < 0.75 and not st.in_cross(x) and not bays[0] - l - 1 < x < bays[1] + 1:
            w = LABEL_CLASSES[cls][0][1]
            y = side * (st.edge[side] - w / 2 - 0.25)
            if rng.random() < 1 / 20:
                yaw, y = with_traffic + rng.uniform(0.14, 0.44), y - side * 0.5
            else:
                yaw = (0.0 if rng.random() < 0.6 else math.pi) + rng.normal(0, 0.06)
            got = st.add_object(cls, x + l / 2, y, yaw, 0.3)
            l = got or l
        x += l + rng.uniform(0.6, 6.0)


def _add_angled_row(st: Street, side: int) -> tuple[float, float]:
    """A stretch of 15-40 m of angled parking bays (45 or 60 degrees to the kerb) along one side,
    mostly nose in; returns where it starts and ends."""
    rng = st.rng
    theta = math.radians(float(rng.choice([45.0, 60.0])))
    base = (0.0 if side < 0 else math.pi) - theta          # nose in, arriving with the traffic of that side
    pitch = rng.uniform(2.5, 2.9) / math.sin(theta)          # bay width along the kerb
    start = x = rng.uniform(-10, 25)
    end = x + rng.uniform(15, 40)
    while x < end:
        if rng.random() < 0.8 and not st.in_cross(x, 2.5):
            cls = st.car_class()
            l, w = LABEL_CLASSES[cls][0][:2]
            depth = l * math.sin(theta) + w * math.cos(theta)
            yaw = base + (math.pi if rng.random() < 0.25 else 0.0) + rng.normal(0, 0.05)
            st.add_object(cls, x, side * (st.edge[side] - 0.3 - depth / 2), yaw, 0.2)
        x += pitch
    return start, end


def _add_moving_traffic(st: Street) -> None:
    """One to six vehicles in the travel lanes, heading with their lane's traffic (a couple of
    degrees off it; one in eight changing lanes, 4-11 degrees; one in twenty turning, 17-70)."""
    rng = st.rng
    for _ in range(int(rng.integers(1, 7))):
        k = int(rng.integers(st.n_lanes))
        lane = float(st.lanes[k]) + rng.normal(0, 0.2)
        yaw = (0.0 if st.forward[k] else math.pi) + rng.normal(0, 0.04)
        u = rng.random()
        if u < 0.125:
            yaw += rng.choice([-1, 1]) * rng.uniform(0.07, 0.2)
            lane += rng.uniform(-1.0, 1.0)
        elif u < 0.175:
            yaw += rng.choice([-1, 1]) * rng.uniform(0.3, 1.22)
        st.add_object(st.car_class(), rng.uniform(-35, 60), lane, yaw, 1.0)


def _add_cross_traffic(st: Street) -> None:
    """Up to three vehicles in the cross street, across the road, and up to two turning from one
    street into the other (25-65 degrees off both)."""
    rng, (x_cross, width) = st.rng, st.cross
    for _ in range(int(rng.integers(0, 4))):
        side = rng.choice([-1, 1])
        far = rng.choice([-1, 1])
        st.add_object(st.car_class(), x_cross + side * width / 4, far * rng.uniform(st.edge[far] + 2, 40),
                      side * math.pi / 2 + rng.normal(0, 0.035), 1.0)
    for _ in range(int(rng.integers(0, 3))):
        k = int(rng.integers(st.n_lanes))
        yaw = (0.0 if st.forward[k] else math.pi) + rng.choice([-1, 1]) * rng.uniform(0.44, 1.13)
        st.add_object(st.car_class(), x_cross + rng.uniform(-width / 3, width / 3), float(st.lanes[k]), yaw, 0.8)


def _add_parking_lot(st: Street, side: int) -> None:
    """An open area's parking lot: a row of cars side by side (one row in five in angled bays),
    and a few parked at random."""
    rng = st.rng
    y_row = side * (st.edge[side] + st.sidewalk + rng.uniform(3, 8))
    x = rng.uniform(0, 15)
    skew = 0.0 if rng.random() < 0.8 else rng.choice([-1, 1]) * rng.uniform(0.35, 0.6)   # angled bays
    for _ in range(int(rng.integers(2, 9))):
        if rng.random() < 0.8:
            yaw = math.pi / 2 * rng.choice([-1, 1]) + skew + rng.normal(0, 0.08)
            st.add_object(st.car_class(), x, y_row, yaw, 0.3)
        x += rng.uniform(2.5, 3.2) / math.cos(skew)
    for _ in range(int(rng.integers(0, 3))):
        st.add_object(st.car_class(), rng.uniform(0, 45), side * rng.uniform(st.edge[side] + st.sidewalk + 2, 35),
                      rng.uniform(-math.pi, math.pi), 0.4)


def _add_pedestrians(st: Street) -> None:
    """Pedestrians, any heading: on the sidewalks, one in five crossing the road, one in ten on a
    parking strip; some with a group around them. A pedestrian whose spot is taken tries twice more."""
    rng, edge = st.rng, st.edge
    for _ in range(min(10, int(rng.poisson(PEDESTRIANS_PER_STREET)))):
        for _attempt in range(3):
            side = rng.choice([-1, 1])
            u = rng.random()
            if u < 0.2:
                x, y = rng.uniform(5, 35), rng.uniform(-edge[-1], edge[1])
            elif u < 0.3 and st.parking[side]:
                x, y = rng.uniform(0, 45), side * rng.uniform(st.travel + 0.3, edge[side] - 0.3)
            else:
                x, y = rng.uniform(-5, 50), side * (edge[side] + rng.uniform(0.5, st.sidewalk - 0.3))
            if st.add_object("Pedestrian", x, y, rng.uniform(-math.pi, math.pi), 0.3):
                if rng.random() < 0.3:
                    for _ in range(int(rng.integers(1, 4))):
                        st.add_object("Pedestrian", x + rng.normal(0, 1.0), y + rng.normal(0, 0.7),
                                      rng.uniform(-math.pi, math.pi), 0.15)
                break


def _add_cyclists(st: Street) -> None:
    """Cyclists: mostly near the road's edge riding with the traffic of their side, some on the
    sidewalk, some crossing the road, a few anywhere on it in any heading. Three tries each."""
    rng, edge = st.rng, st.edge
    for _ in range(min(8, int(rng.poisson(CYCLISTS_PER_STREET)))):
        for _attempt in range(3):
            side = rng.choice([-1, 1])
            x, u = rng.uniform(-5, 55), rng.random()
            if u < 0.65:
                y = side * (st.travel - rng.uniform(0.4, 1.0))
                yaw = (0.0 if side < 0 else math.pi) + rng.normal(0, 0.06)
            elif u < 0.8:
                y = side * (edge[side] + rng.uniform(0.5, max(0.6, st.sidewalk - 0.4)))
                yaw = (0.0 if rng.random() < 0.5 else math.pi) + rng.normal(0, 0.1)
            elif u < 0.9:
                x, y = rng.uniform(5, 40), rng.uniform(-edge[-1], edge[1])
                yaw = rng.choice([-1, 1]) * math.pi / 2 + rng.normal(0, 0.3)
            else:
                y, yaw = rng.uniform(-st.travel, st.travel), rng.uniform(-math.pi, math.pi)
            if st.add_object("Cyclist", x, y, yaw, 0.4):
                break


# ----------------------------------------------------- from the road frame to the LiDAR frame


def road_to_lidar(x, y, road):
    """Road-frame ``(X, Y)`` -> LiDAR-frame ``(x, y)`` (origin at the ego, rotated by the road's heading)."""
    c, s = math.cos(road["heading"]), math.sin(road["heading"])
    y = y - road["y_ego"]
    return c * x - s * y, s * x + c * y


def distractor_primitive(geom, albedo: float, porosity: float, road, ground: Ground) -> Primitive:
    """A distractor's road-frame geometry (z from the ground) as a LiDAR-frame primitive.

    Its heights count from the ground at its centre; a part that stands on the ground (bottom at
    0: a wall, a pole, a trunk) reaches down to the lowest ground under its footprint, 5 cm below,
    so that no gap opens under it on a slope (the part under the ground is hidden by it)."""
    x, y = road_to_lidar(geom[1], geom[2], road)
    gc = float(ground.height(x, y))
    if geom[0] == "box":
        zc, l, w, h = geom[3:7]
        yaw = geom[7] + road["heading"]
        z0, z1 = zc - h / 2, zc + h / 2
        z0 = ground.footprint_min(x, y, l, w, yaw, n=max(3, int(l // 4) + 2)) - 0.05 if z0 <= 1e-9 else gc + z0
        z1 = gc + z1
        return Primitive("box", (x, y, (z0 + z1) / 2, l, w, z1 - z0, yaw), -1, albedo, porosity)
    if geom[0] == "cyl":
        r, z0, z1 = geom[3:]
        z0 = ground.footprint_min(x, y, 2 * r, 2 * r, 0.0, 3) - 0.05 if z0 <= 1e-9 else gc + z0
        return Primitive("cyl", (x, y, r, z0, gc + z1), -1, albedo, porosity)
    z, r = geom[3:]
    return Primitive("sph", (x, y, gc + z, r), -1, albedo, porosity)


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
