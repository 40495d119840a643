"""The LiDAR scene simulator and the KITTI-format frames it writes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pointenet.data.kitti import KittiDetection, boxes_to_image_bbox, png_size, wrap_angle
from pointenet.data.kitti_label import difficulty
from pointenet.data.lidar_sim import (CALIB, IMAGE_SIZE, MIN_POINTS, Sensor, simulate_frame,
                                      write_simulated_kitti)
from pointenet.ops.boxes import bev_iou, points_in_boxes

N_FRAMES = 6
SEED = 3


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    summary = write_simulated_kitti(root, N_FRAMES, seed=SEED, val_fraction=0.34)
    return root, summary


@pytest.fixture(scope="module")
def frames():
    return [simulate_frame((SEED, i)) for i in range(N_FRAMES)]


def part_reach(geom) -> tuple[float, float, float, float]:
    """How far an object part (``box``, ``cyl`` or sphere geometry, in the object's frame) reaches:
    (|x| extent, |y| extent, lowest z, highest z)."""
    if geom[0] == "box":
        _, x, y, zc, pl, pw, ph, _ = geom
        return abs(x) + pl / 2, abs(y) + pw / 2, zc - ph / 2, zc + ph / 2
    if geom[0] == "cyl":
        _, x, y, r, z0, z1 = geom
        return abs(x) + r, abs(y) + r, z0, z1
    _, x, y, z, r = geom
    return abs(x) + r, abs(y) + r, z - r, z + r


def test_deterministic_by_seed():
    a, b, c = simulate_frame(11), simulate_frame(11), simulate_frame(12)
    np.testing.assert_array_equal(a["points"], b["points"])
    for key in a["annotation"]:
        np.testing.assert_array_equal(a["annotation"][key], b["annotation"][key])
    np.testing.assert_array_equal(a["gt_boxes"], b["gt_boxes"])
    assert a["points"].shape != c["points"].shape or not np.array_equal(a["points"], c["points"])


def test_points_look_like_a_kitti_scan(frames):
    sensor = Sensor()
    for f in frames:
        pts = f["points"]
        assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
        assert 60_000 < len(pts) < 200_000
        assert np.isfinite(pts).all()
        assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1
        rng = np.linalg.norm(pts[:, :3], axis=1)
        assert rng.max() <= sensor.max_range + 0.2
        # the ground is the lowest surface (1.73 m below the sensor under it, not flat); nothing lies below it
        above = pts[:, 2] - f["ground"].height(pts[:, 0], pts[:, 1])
        assert abs(np.percentile(above, 1)) < 0.05 and above.min() > -0.15
        z0, gx, gy = f["ground"].height_and_gradient(0.0, 0.0)     # the ego stands on it, level
        assert abs(z0 + sensor.height) < 1e-9 and abs(gx) < 1e-9 and abs(gy) < 1e-9
        # 360 degree sweep: points in every azimuth quadrant
        az = np.arctan2(pts[:, 1], pts[:, 0])
        assert all(((az >= a) & (az < a + math.pi / 2)).sum() > 1000 for a in (-math.pi, -math.pi / 2, 0, math.pi / 2))
        # 64 beams: elevations cluster on at most 64 lines (ground rings)
        el = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
        assert -25.5 < el.min() and el.max() < 60


def test_written_frames_read_back(written, frames):
    root, summary = written
    assert summary["frames"] == N_FRAMES and summary["train"] + summary["val"] == N_FRAMES
    assert summary["val"] == round(N_FRAMES * 0.34) and summary["frames_per_minute"] > 0
    sets = {name: (root / "ImageSets" / f"{name}.txt").read_text().split() for name in ("train", "val", "trainval")}
    assert sorted(sets["train"] + sets["val"]) == sets["trainval"] and not set(sets["train"]) & set(sets["val"])
    ds = KittiDetection(root, imageset="trainval")
    assert len(ds) == N_FRAMES and ds.velodyne_dir.name == "velodyne"
    assert [KittiDetection(root, imageset=s).frame_ids for s in ("train", "val")] == [sets["train"], sets["val"]]
    for i, f in enumerate(frames):
        item = ds[i]
        assert item["frame_id"] == f"{i:06d}" and item["image_size"] == IMAGE_SIZE
        assert png_size(root / "training" / "image_2" / f"{i:06d}.png") == IMAGE_SIZE
        np.testing.assert_array_equal(item["points"], f["points"])
        np.testing.assert_array_equal(item["calib"].P2, np.reshape(CALIB["P2"], (3, 4)))
        assert list(item["gt_names"]) == list(f["gt_names"])
        np.testing.assert_allclose(item["gt_boxes"][:, :6], f["gt_boxes"][:, :6], atol=2e-4)
        np.testing.assert_allclose(wrap_angle(item["gt_boxes"][:, 6] - f["gt_boxes"][:, 6]), 0, atol=2e-4)
        assert list(item["annotation"]["name"]) == list(f["annotation"]["name"])
        np.testing.assert_allclose(item["annotation"]["bbox"], f["annotation"]["bbox"], atol=1e-4)
        np.testing.assert_array_equal(item["annotation"]["occluded"], f["annotation"]["occluded"])


def test_write_refuses_a_used_folder(written):
    root, _ = written
    with pytest.raises(ValueError, match="already holds files"):
        write_simulated_kitti(root, 1)
    with pytest.raises(ValueError, match="n_frames"):
        write_simulated_kitti(root / "x", 0)
    with pytest.raises(ValueError, match="val_fraction"):
        write_simulated_kitti(root / "y", 2, val_fraction=1.0)


def test_labelled_boxes_hold_their_points(frames):
    for f in frames:
        boxes = f["gt_boxes"]
        assert len(boxes) >= 3
        inside = points_in_boxes(torch.from_numpy(f["points"]).double(), torch.from_numpy(boxes)).numpy()
        counts = inside.sum(0)
        assert (counts >= 1).all(), counts
        assert (f["gt_num_points"] >= MIN_POINTS).all()
        # the object's own hits stay inside its box despite the range noise
        assert counts.sum() >= 0.9 * f["gt_num_points"].sum()
        # objects stand on the ground (under their centre) and do not overlap each other
        np.testing.assert_allclose(boxes[:, 2] - boxes[:, 5] / 2, f["ground"].height(boxes[:, 0], boxes[:, 1]),
                                   atol=1e-9)
        iou = bev_iou(torch.from_numpy(boxes), torch.from_numpy(boxes)).numpy()
        np.testing.assert_allclose(iou - np.diag(np.diag(iou)), 0, atol=1e-12)


def test_point_density_falls_with_distance(frames):
    dist, hits = [], []
    for f in frames:
        visible = f["annotation"]["occluded"][f["annotation"]["name"] != "DontCare"] <= 1
        car = (f["gt_names"] == "Car") & visible
        dist += np.linalg.norm(f["gt_boxes"][car, :2], axis=1).tolist()
        hits += f["gt_num_points"][car].tolist()
    dist, hits = np.array(dist), np.array(hits)
    near, far = hits[dist < 20], hits[dist > 30]
    assert len(near) >= 5 and len(far) >= 5, (len(near), len(far))
    assert np.median(near) > 4 * np.median(far)
    # monotone trend overall: rank correlation between distance and point count is strongly negative
    rd, rh = np.argsort(np.argsort(dist)), np.argsort(np.argsort(hits))
    assert np.corrcoef(rd, rh)[0, 1] < -0.6


def test_labels_lie_in_the_image_and_spread_over_difficulties(frames):
    height, width = IMAGE_SIZE
    levels, occlusion, truncation, names = [], [], [], []
    for f in frames:
        ann = f["annotation"]
        bb = ann["bbox"]
        assert ((bb[:, 0] >= 0) & (bb[:, 2] <= width - 1) & (bb[:, 1] >= 0) & (bb[:, 3] <= height - 1)).all()
        assert ((bb[:, 2] > bb[:, 0]) & (bb[:, 3] > bb[:, 1])).all()
        real = ann["name"] != "DontCare"
        # the 2D box is the clipped projection of the 3D box
        np.testing.assert_allclose(bb[real], boxes_to_image_bbox(f["gt_boxes"], f["calib"], IMAGE_SIZE), atol=1e-9)
        assert (ann["location"][real, 2] > 0).all()
        assert ((ann["truncated"][real] >= 0) & (ann["truncated"][real] <= 1)).all()
        assert set(ann["occluded"][real]) <= {0, 1, 2, 3} and (ann["occluded"][~real] == -1).all()
        levels += difficulty(ann)[real].tolist()
        occlusion += ann["occluded"][real].tolist()
        truncation += ann["truncated"][real].tolist()
        names += ann["name"][real].tolist()
    levels = np.array(levels)
    assert (levels == 0).sum() >= 3 and (levels >= 1).sum() >= 3
    assert {0, 1, 2} <= set(occlusion)
    assert max(truncation) > 0.1 and np.median(truncation) == 0
    assert {"Car", "Pedestrian"} <= set(names)


def test_object_sizes_are_realistic(frames):
    """KITTI-like sizes: within SIZE_CLIP standard deviations of the class means (camera order h, w, l)."""
    from pointenet.data.lidar_sim.shapes import LABEL_CLASSES, SIZE_CLIP

    for f in frames:
        ann = f["annotation"]
        for name in ("Car", "Pedestrian", "Cyclist"):
            mean, std = (np.array(v)[::-1] for v in LABEL_CLASSES[name])
            dims = ann["dimensions"][ann["name"] == name]
            if len(dims):
                assert (np.abs(dims - mean) <= SIZE_CLIP * std + 1e-4).all(), (name, dims)


def test_cli_simulate(tmp_path, capsys):
    from pointenet.cli.main import build_parser, main

    assert build_parser().parse_args(["detect", "simulate", "--out", "x"]).frames == 200
    out = tmp_path / "cli"
    assert main(["detect", "simulate", "--out", str(out), "--frames", "2", "--seed", "5", "--val-fraction", "0.5"]) == 0
    assert "wrote 2 frames (1 train, 1 val)" in capsys.readouterr().out
    assert len(KittiDetection(out, imageset="val")) == 1
    assert main(["detect", "simulate", "--out", str(out), "--frames", "2"]) == 2
    assert "already holds files" in capsys.readouterr().err


def test_bev_png(tmp_path, frames):
    pytest.importorskip("matplotlib")
    from pointenet.engine.plots import bev_png

    f = frames[0]
    pred = f["gt_boxes"][:2].copy()
    pred[:, :2] += 0.5
    path = bev_png(tmp_path / "bev.png", f["points"], gt_boxes=f["gt_boxes"], pred_boxes=torch.from_numpy(pred),
                   title="frame 0", limits=(-10, 60, -30, 30))
    h, w = png_size(path)
    assert h > 300 and w > 300
    assert bev_png(tmp_path / "empty.png", np.zeros((0, 4))).is_file()


def test_object_parts_lie_inside_their_box():
    """Every primitive of every object class lies >= 3 cm inside the labelled box (bottom: on the ground)."""
    from pointenet.data.lidar_sim.shapes import INSET, car_parts, cyclist_parts, pedestrian_parts, sample_size

    rng = np.random.default_rng(0)
    makers = {"Car": car_parts, "Van": lambda l, w, h, r: car_parts(l, w, h, r, van=True),
              "Pedestrian": pedestrian_parts, "Cyclist": cyclist_parts}
    for _ in range(100):
        for cls, make in makers.items():
            l, w, h = sample_size(rng, cls)
            for geom, albedo in make(l, w, h, rng):
                assert 0 < albedo < 1
                assert geom[0] != "box" or geom[-1] == 0  # parts are not rotated in the box
                reach = part_reach(geom)
                margin = min(l / 2 - reach[0], w / 2 - reach[1], h - reach[3])
                assert margin >= INSET - 1e-9 and reach[2] >= 0, (cls, geom)
