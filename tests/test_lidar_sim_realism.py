"""Realism of the LiDAR street simulator: KITTI-like size and heading spreads, a ground that is not
flat with the objects standing on it, labels that hold their objects' points, determinism.

Street-level statistics come from :func:`generate_street` alone (no ray casting: fast, so many
streets); the rest from a handful of seeded frames.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from pointenet.data.lidar_sim import MIN_POINTS, SIMULATOR_VERSION, simulate_frame
from pointenet.data.lidar_sim.shapes import INSET, LABEL_CLASSES, SIZE_CLIP, object_parts, sample_size
from pointenet.data.lidar_sim.street import generate_street
from pointenet.ops.boxes import points_in_boxes
from test_lidar_sim import part_reach

#: KITTI-like targets (l, w, h) and their standard deviations.
TARGETS = {"Car": ((3.9, 1.6, 1.5), (0.4, 0.1, 0.15)),
           "Pedestrian": ((0.8, 0.6, 1.75), (0.2, 0.1, 0.1)),
           "Cyclist": ((1.75, 0.6, 1.75), (0.2, 0.1, 0.1))}
N_STREETS = 80
FRAME_SEEDS = [(21, i) for i in range(4)]


@pytest.fixture(scope="module")
def streets():
    return [generate_street(np.random.default_rng((100, i))) for i in range(N_STREETS)]


@pytest.fixture(scope="module")
def frames():
    return [simulate_frame(s) for s in FRAME_SEEDS]


def _axis_deviation_deg(yaw):
    r = np.mod(np.asarray(yaw), math.pi / 2)
    return np.degrees(np.minimum(r, math.pi / 2 - r))


def test_size_spreads_are_kitti_like(streets):
    """Per class, mean within 10 % and standard deviation within a factor 1.5 of the KITTI-like
    target (the first simulator's car heights, 0.08 m, and lengths, 0.25 m, fail this)."""
    for cls, (mean, std) in TARGETS.items():
        lwh = np.array([o[1][2:5] for objects, _, _ in streets for o in objects if o[0] == cls])
        assert len(lwh) >= 100, (cls, len(lwh))
        got_mean, got_std = lwh.mean(0), lwh.std(0)
        np.testing.assert_array_less(np.abs(got_mean - mean), 0.1 * np.array(mean), err_msg=cls)
        ratio = got_std / np.array(std)
        assert ((ratio > 1 / 1.5) & (ratio < 1.5)).all(), (cls, got_std)


def test_extreme_sizes_still_fit_their_parts():
    """At every corner of the clipped size range, each part of each class lies INSET inside the box."""
    rng = np.random.default_rng(0)
    for cls, (mean, std) in LABEL_CLASSES.items():
        lo, hi = np.subtract(mean, SIZE_CLIP * np.array(std)), np.add(mean, SIZE_CLIP * np.array(std))
        for l, w, h in itertools.product(*zip(lo, hi)):
            for geom, _ in object_parts(cls, l, w, h, rng):
                reach = part_reach(geom)
                margin = min(l / 2 - reach[0], w / 2 - reach[1], h - reach[3])
                assert margin >= INSET - 1e-9 and reach[2] >= 0, (cls, (l, w, h), geom)
    sizes = np.array([sample_size(rng, "Car") for _ in range(2000)])
    assert np.corrcoef(sizes[:, 0], sizes[:, 1])[0, 1] > 0.4          # longer cars are wider


def test_headings_are_not_axis_aligned(streets):
    """Cars and vans ahead (road frame, 0-60 m): under 27 % within 1 degree of a multiple of pi/2
    (the first simulator: 32 %), 8-30 % more than 10 degrees off (it: 4 %); pedestrians face any way."""
    yaw = np.array([o[1][5] for objects, _, _ in streets for o in objects
                    if o[0] in ("Car", "Van") and 0 < o[1][0] < 60])
    dev = _axis_deviation_deg(yaw)
    assert len(dev) > 500
    assert (dev < 1).mean() < 0.27, (dev < 1).mean()
    assert 0.08 < (dev > 10).mean() < 0.30, (dev > 10).mean()
    ped = np.array([o[1][5] for objects, _, _ in streets for o in objects if o[0] == "Pedestrian"])
    counts = np.histogram(np.mod(ped, 2 * math.pi), bins=8, range=(0, 2 * math.pi))[0]
    assert counts.min() > 0.5 * len(ped) / 8, counts


def test_enough_pedestrians_and_cyclists_ahead(streets):
    """Per street, in the camera's wedge (0-50 m ahead, +-40 degrees): >= 2.3 pedestrians and
    >= 1.5 cyclists (the first simulator: 1.8 and 0.6)."""
    counts = {"Pedestrian": 0, "Cyclist": 0}
    for objects, _, road in streets:
        for cls, (x, y, *_rest) in objects:
            if cls in counts and 0 < x < 50 and abs(y - road["y_ego"]) < x * math.tan(math.radians(40)):
                counts[cls] += 1
    assert counts["Pedestrian"] / N_STREETS >= 2.3 and counts["Cyclist"] / N_STREETS >= 1.5, counts


def test_ground_is_not_flat_and_objects_stand_on_it(frames):
    bottoms, seen = [], []
    for f in frames:
        ground, pts, owner = f["ground"], f["points"], f["point_object"]
        x, y = np.meshgrid(np.linspace(0, 60, 61), np.linspace(-20, 20, 41))
        assert np.ptp(ground.height(x, y)) > 0.15                        # the model: not flat
        # the scan follows it: the ground returns 5-40 m ahead spread over more than 10 cm of height
        free = owner < 0
        on_ground = free & (np.abs(pts[:, 2] - ground.height(pts[:, 0], pts[:, 1])) < 0.05)
        ahead = on_ground & (pts[:, 0] > 5) & (pts[:, 0] < 40) & (np.abs(pts[:, 1]) < 20)
        assert on_ground.mean() > 0.3
        assert np.percentile(pts[ahead, 2], 95) - np.percentile(pts[ahead, 2], 5) > 0.1
        for b in f["gt_boxes"]:
            bottom = b[2] - b[5] / 2
            bottoms.append(bottom)
            # on the ground under its centre, and within a slope's reach of it under its corners
            assert abs(bottom - ground.height(b[0], b[1])) < 1e-6
            c, s = math.cos(b[6]), math.sin(b[6])
            u, v = np.array([-1, 1, 1, -1]) * b[3] / 2, np.array([-1, -1, 1, 1]) * b[4] / 2
            assert np.abs(ground.height(b[0] + c * u - s * v, b[1] + s * u + c * v) - bottom).max() < 0.15
            # ... and on the ground the scan saw: a plane through the free returns within 1 m of
            # its footprint (refitted without those 5 cm off it), where they spread over both
            # directions (not a single scan line), passes within a few cm of its bottom
            r = np.hypot(pts[:, 0] - b[0], pts[:, 1] - b[1])
            half = 0.5 * math.hypot(b[3], b[4])
            ring = free & (r > half + 0.2) & (r < half + 1.0) & (pts[:, 2] < bottom + 0.3)
            if ring.sum() >= 20 and pts[ring, :2].std(0).min() > 0.4:
                a = np.c_[np.ones(ring.sum()), pts[ring, 0] - b[0], pts[ring, 1] - b[1]]
                z = pts[ring, 2].astype(np.float64)
                for _ in range(2):
                    coef = np.linalg.lstsq(a, z, rcond=None)[0]
                    keep = np.abs(a @ coef - z) < 0.05
                    a, z = a[keep], z[keep]
                seen.append(coef[0] - bottom)
    seen = np.abs(seen)
    assert len(seen) >= 10 and np.median(seen) < 0.015 and seen.max() < 0.06, np.sort(seen)
    assert np.std(bottoms) > 0.05                                            # the labels' z follows it


def test_labelled_boxes_hold_their_objects_points(frames):
    """Every point hit on a labelled object lies in its box enlarged by 5 cm (range noise: 2 cm)."""
    for f in frames:
        boxes, owner = f["gt_boxes"], f["point_object"]
        assert len(boxes) >= 3 and owner.shape == (len(f["points"]),)
        np.testing.assert_array_equal(np.bincount(owner[owner >= 0], minlength=len(boxes)), f["gt_num_points"])
        assert (f["gt_num_points"] >= MIN_POINTS).all()
        grown = boxes.copy()
        grown[:, 3:6] += 0.1
        mine = owner >= 0
        inside = points_in_boxes(torch.from_numpy(f["points"][mine, :3]).double(), torch.from_numpy(grown)).numpy()
        assert inside[np.arange(mine.sum()), owner[mine]].all()


def test_deterministic_by_seed(frames):
    again = simulate_frame(FRAME_SEEDS[0])
    f = frames[0]
    for key in ("points", "gt_boxes", "gt_num_points", "point_object"):
        np.testing.assert_array_equal(again[key], f[key])
    for key in f["annotation"]:
        np.testing.assert_array_equal(again["annotation"][key], f["annotation"][key])
    x, y = np.meshgrid(np.linspace(-50, 80, 27), np.linspace(-40, 40, 17))
    np.testing.assert_array_equal(again["ground"].height(x, y), f["ground"].height(x, y))
    assert not np.array_equal(frames[1]["ground"].height(x, y), f["ground"].height(x, y))


def test_cache_names_carry_the_simulator_version(tmp_path):
    from pointenet.data.scenes import SimulatedScenes

    SimulatedScenes("val", 1, 256, frame_seed=7, cache=str(tmp_path)).frame(0)
    assert [p.name for p in tmp_path.iterdir()] == [f"sim-v{SIMULATOR_VERSION}-7-1-0.npz"]
