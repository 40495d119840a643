"""KITTI detection data: Velodyne scans, PNG sizes, calibration, box conventions, data set, results."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pointenet.data.kitti import (Calibration, KittiDataError, KittiDetection, boxes_camera_to_lidar,
                                  boxes_lidar_to_camera, boxes_to_image_bbox, fov_mask, observation_angle,
                                  png_size, read_velodyne, wrap_angle, write_detections)
from pointenet.data.kitti_label import empty_annotation, read_label
from pointenet.data.lidar_sim import CALIB, blank_png, default_calibration
from pointenet.ops.boxes import box_corners, points_in_boxes

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
IMAGE = (375, 1242)


@pytest.fixture(scope="module")
def kitti_root() -> Path:
    if not (KITTI / "training" / "velodyne").is_dir():
        pytest.skip("../shared/data/kitti is absent")
    return KITTI


def axis_calibration() -> Calibration:
    """The ideal KITTI axes: LiDAR x -> camera z, y -> -x, z -> -y, no offsets; a pinhole P2."""
    tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]])
    p2 = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
    return Calibration.from_matrices(p2, np.eye(3), tr)


def random_calibration(rng) -> Calibration:
    """A KITTI-like calibration with random small rotations and offsets (for inverse tests)."""
    def rot(a, b, c):
        rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
        ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
        return rx @ ry @ rz
    base = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    tr = np.concatenate([rot(*rng.normal(0, 0.02, 3)) @ base, rng.normal(0, 0.3, (3, 1))], 1)
    p2 = np.array([[720.0, 0, 610, 45], [0, 720, 175, -0.3], [0, 0, 1, 0.005]])
    return Calibration.from_matrices(p2, rot(*rng.normal(0, 0.01, 3)), tr)


def random_boxes(rng, n) -> np.ndarray:
    xyz = rng.uniform([-40, -30, -2.5], [60, 30, 1.0], (n, 3))
    size = rng.uniform([0.5, 0.4, 1.0], [6.0, 2.5, 3.0], (n, 3))
    return np.concatenate([xyz, size, rng.uniform(-math.pi, math.pi, (n, 1))], 1)


def calib_text(drop=None, **override) -> str:
    mats = dict(CALIB)
    mats.update(override)
    return "".join(f"{k}: {' '.join(map(str, v))}\n" for k, v in mats.items() if k != drop)


# --------------------------------------------------------------------------------------------
# real frames (skip when ../shared/data/kitti is absent)


def test_real_frames_load_in_both_layouts(kitti_root, tmp_path):
    full = KittiDetection(kitti_root)
    assert full.velodyne_dir.name == "velodyne" and len(full) == 6
    reduced_root = tmp_path / "kitti"
    split = reduced_root / "training"
    for name in ("calib", "image_2", "label_2"):
        shutil.copytree(kitti_root / "training" / name, split / name)
    (split / "velodyne_reduced").mkdir()
    crops = {}
    for i in range(len(full)):
        item = full[i]
        mask = fov_mask(item["points"], item["calib"], item["image_size"])
        assert 0.05 < mask.mean() < 0.5          # the camera sees a slice of the 360 deg scan
        crops[item["frame_id"]] = item["points"][mask]
        crops[item["frame_id"]].tofile(split / "velodyne_reduced" / f"{item['frame_id']}.bin")
    reduced = KittiDetection(reduced_root)      # "auto" prefers velodyne_reduced
    assert reduced.velodyne_dir.name == "velodyne_reduced"
    assert reduced.frame_ids == full.frame_ids
    for i in range(len(full)):
        a, b = full[i], reduced[i]
        assert a["points"].dtype == np.float32 and a["points"].shape[1] == 4
        np.testing.assert_array_equal(b["points"], crops[b["frame_id"]])
        assert a["image_size"] == b["image_size"] and min(a["image_size"]) > 100
        np.testing.assert_array_equal(a["gt_boxes"], b["gt_boxes"])
        assert list(a["gt_names"]) == [n for n in a["annotation"]["name"] if n != "DontCare"]
    testing = KittiDetection(kitti_root, split="testing")
    item = testing[0]
    assert "annotation" not in item and item["points"].shape[1] == 4


def test_real_box_points_project_into_2d_boxes(kitti_root):
    ds = KittiDetection(kitti_root)
    n_checked = 0
    for i in range(len(ds)):
        item = ds[i]
        ann, calib = item["annotation"], item["calib"]
        keep = ann["name"] != "DontCare"
        inside = points_in_boxes(torch.from_numpy(item["points"]).double(), torch.from_numpy(item["gt_boxes"])).numpy()
        uv, depth = calib.lidar_to_image(item["points"])
        for k, (name, bb) in enumerate(zip(ann["name"][keep], ann["bbox"][keep])):
            m = inside[:, k]
            if name == "Car":
                assert m.sum() > 0, f"frame {item['frame_id']}: a Car box holds no LiDAR point"
            if not m.any():
                continue
            margin = 5.0
            ok = (uv[m, 0] >= bb[0] - margin) & (uv[m, 0] <= bb[2] + margin) & \
                 (uv[m, 1] >= bb[1] - margin) & (uv[m, 1] <= bb[3] + margin) & (depth[m] > 0)
            assert ok.mean() > 0.8, (item["frame_id"], name, ok.mean())
            n_checked += 1
    assert n_checked >= 8


def test_real_projected_3d_boxes_match_labelled_2d_boxes(kitti_root):
    ds = KittiDetection(kitti_root)
    for i in range(len(ds)):
        item = ds[i]
        ann = item["annotation"]
        keep = (ann["name"] != "DontCare") & (ann["truncated"] < 0.1)
        proj = boxes_to_image_bbox(item["gt_boxes"][keep[ann["name"] != "DontCare"]], item["calib"], item["image_size"])
        lab = ann["bbox"][keep]
        lo, hi = np.maximum(proj[:, :2], lab[:, :2]), np.minimum(proj[:, 2:], lab[:, 2:])
        inter = np.prod(np.clip(hi - lo, 0, None), 1)
        union = np.prod(proj[:, 2:] - proj[:, :2], 1) + np.prod(lab[:, 2:] - lab[:, :2], 1) - inter
        assert (inter / union > 0.7).all(), (item["frame_id"], inter / union)


def test_real_box_and_calib_round_trips(kitti_root):
    ds = KittiDetection(kitti_root)
    for i in range(len(ds)):
        item = ds[i]
        ann, calib = item["annotation"], item["calib"]
        keep = ann["name"] != "DontCare"
        loc, dims, ry = boxes_lidar_to_camera(item["gt_boxes"], calib)
        np.testing.assert_allclose(loc, ann["location"][keep], atol=1e-9)
        np.testing.assert_allclose(dims, ann["dimensions"][keep], atol=1e-12)
        np.testing.assert_allclose(wrap_angle(ry - ann["rotation_y"][keep]), 0, atol=1e-12)
        pts = item["points"][:, :3].astype(np.float64)
        np.testing.assert_allclose(calib.rect_to_lidar(calib.lidar_to_rect(pts)), pts, atol=1e-9)
        # the LiDAR box's bottom face is the label's location, to within the neglected tilt
        bottom = box_corners(torch.from_numpy(item["gt_boxes"])).numpy()[:, :4].mean(1)
        np.testing.assert_allclose(calib.lidar_to_rect(bottom), ann["location"][keep], atol=0.05)


# --------------------------------------------------------------------------------------------
# calibration and box conventions (oracles, no data needed)


def test_calibration_transforms_invert_each_other():
    rng = np.random.default_rng(0)
    for _ in range(5):
        calib = random_calibration(rng)
        pts = rng.uniform(-50, 50, (200, 3))
        np.testing.assert_allclose(calib.rect_to_lidar(calib.lidar_to_rect(pts)), pts, atol=1e-9)
        np.testing.assert_allclose(calib.lidar_to_rect(calib.rect_to_lidar(pts)), pts, atol=1e-9)
        # image projection: back-project pixels at known depths and project them again
        uv = rng.uniform([0, 0], [1242, 375], (200, 2))
        z = rng.uniform(1, 80, 200)
        P = calib.P2
        x = (uv[:, 0] * (z + P[2, 3]) - P[0, 2] * z - P[0, 3]) / P[0, 0]
        y = (uv[:, 1] * (z + P[2, 3]) - P[1, 2] * z - P[1, 3]) / P[1, 1]
        got_uv, got_depth = calib.rect_to_image(np.stack([x, y, z], 1))
        np.testing.assert_allclose(got_uv, uv, atol=1e-6)
        np.testing.assert_allclose(got_depth, z, atol=1e-12)
        lidar = calib.rect_to_lidar(np.stack([x, y, z], 1))
        np.testing.assert_allclose(calib.lidar_to_image(lidar)[0], uv, atol=1e-6)


def test_box_conventions_against_geometry():
    calib = axis_calibration()
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 50)
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    corners = box_corners(torch.from_numpy(boxes)).numpy()
    # location = bottom-face centre in the camera frame; dims = (h, w, l)
    np.testing.assert_allclose(calib.lidar_to_rect(corners[:, :4].mean(1)), loc, atol=1e-9)
    np.testing.assert_allclose(dims, boxes[:, [5, 4, 3]], atol=1e-12)
    # heading: the front face (corners 0, 1) lies along (cos ry, 0, -sin ry) in the camera frame
    heading = calib.lidar_to_rect(corners[:, :2].mean(1)) - calib.lidar_to_rect(corners[:, :4].mean(1))
    heading /= np.linalg.norm(heading, axis=1, keepdims=True)
    np.testing.assert_allclose(heading, np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], 1), atol=1e-9)
    # a car facing the camera's +x (ry = 0) has LiDAR yaw -pi/2 (it points to the LiDAR's -y)
    b = boxes_camera_to_lidar([[0.0, 1.6, 10.0]], [[1.5, 1.6, 3.9]], [0.0], calib)
    np.testing.assert_allclose(b, [[10.0, 0.0, -1.6 + 0.75, 3.9, 1.6, 1.5, -math.pi / 2]], atol=1e-12)


def test_box_conversions_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(5):
        calib = random_calibration(rng)
        boxes = random_boxes(rng, 40)
        back = boxes_camera_to_lidar(*boxes_lidar_to_camera(boxes, calib), calib)
        np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=1e-9)
        np.testing.assert_allclose(wrap_angle(back[:, 6] - boxes[:, 6]), 0, atol=1e-12)
        assert (back[:, 6] >= -math.pi).all() and (back[:, 6] < math.pi).all()
        loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
        loc2, dims2, ry2 = boxes_lidar_to_camera(boxes_camera_to_lidar(loc, dims, ry, calib), calib)
        np.testing.assert_allclose(loc2, loc, atol=1e-9)
        np.testing.assert_allclose(wrap_angle(ry2 - ry), 0, atol=1e-12)
    assert boxes_camera_to_lidar(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), calib).shape == (0, 7)
    with pytest.raises(ValueError, match="disagree"):
        boxes_camera_to_lidar(np.zeros((2, 3)), np.zeros((3, 3)), np.zeros(2), calib)


def test_fov_mask_against_back_projected_pixels():
    rng = np.random.default_rng(3)
    calib = random_calibration(rng)
    P = calib.P2
    uv = rng.uniform([-300, -200], [1542, 575], (2000, 2))
    z = rng.uniform(-20, 60, 2000)
    x = (uv[:, 0] * (z + P[2, 3]) - P[0, 2] * z - P[0, 3]) / P[0, 0]
    y = (uv[:, 1] * (z + P[2, 3]) - P[1, 2] * z - P[1, 3]) / P[1, 1]
    lidar = calib.rect_to_lidar(np.stack([x, y, z], 1))
    expected = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 1242) & (uv[:, 1] >= 0) & (uv[:, 1] < 375)
    got = fov_mask(np.concatenate([lidar, np.zeros((2000, 1))], 1), calib, IMAGE)
    assert got.dtype == bool and got.shape == (2000,)
    np.testing.assert_array_equal(got, expected)
    assert 100 < expected.sum() < 1900


def test_boxes_to_image_bbox():
    calib = default_calibration()
    rng = np.random.default_rng(4)
    boxes = random_boxes(rng, 200)
    boxes[:, 0] = np.abs(boxes[:, 0]) + 5
    front = calib.lidar_to_rect(box_corners(torch.from_numpy(boxes)).numpy().reshape(-1, 3)).reshape(-1, 8, 3)
    in_front = (front[..., 2] > 0.1).all(1)
    uv, _ = calib.rect_to_image(front.reshape(-1, 3))
    uv = uv.reshape(-1, 8, 2)
    oracle = np.concatenate([uv.min(1), uv.max(1)], 1)
    got = boxes_to_image_bbox(boxes, calib, None)
    np.testing.assert_allclose(got[in_front], oracle[in_front], atol=1e-6)
    clipped = boxes_to_image_bbox(boxes, calib, IMAGE)
    assert (clipped[:, [0, 2]] >= 0).all() and (clipped[:, [0, 2]] <= 1241).all()
    assert (clipped[:, [1, 3]] >= 0).all() and (clipped[:, [1, 3]] <= 374).all()
    assert (clipped[:, 2] >= clipped[:, 0]).all() and (clipped[:, 3] >= clipped[:, 1]).all()
    # a box crossing the camera plane: finite, and it covers the projection of its front part
    cross = np.array([[0.0, -1.5, -0.9, 6.0, 1.8, 1.5, 0.0]])
    out = boxes_to_image_bbox(cross, calib, None)
    assert np.isfinite(out).all() and out[0, 2] > out[0, 0]
    part = boxes_to_image_bbox(np.array([[1.7, -1.5, -0.9, 2.6, 1.8, 1.5, 0.0]]), calib, None)
    assert out[0, 0] <= part[0, 0] + 1e-6 and out[0, 2] >= part[0, 2] - 1e-6
    # behind the camera, or outside the image: all zeros
    behind = np.array([[-10.0, 0.0, -0.9, 4.0, 1.8, 1.5, 0.3], [10.0, 60.0, -0.9, 4.0, 1.8, 1.5, 0.3]])
    np.testing.assert_array_equal(boxes_to_image_bbox(behind, calib, IMAGE), 0.0)
    assert boxes_to_image_bbox(np.zeros((0, 7)), calib, IMAGE).shape == (0, 4)


# --------------------------------------------------------------------------------------------
# readers: fixture files with known defects


def test_read_velodyne(tmp_path):
    pts = np.random.default_rng(5).normal(size=(100, 4)).astype(np.float32)
    path = tmp_path / "scan.bin"
    pts.tofile(path)
    out = read_velodyne(path)
    assert out.dtype == np.float32 and out.shape == (100, 4)
    np.testing.assert_array_equal(out, pts)
    path.write_bytes(pts.tobytes()[:-3])
    with pytest.raises(KittiDataError, match=rf"^{path}: 1597 bytes is not a whole number of 16-byte"):
        read_velodyne(path)
    path.write_bytes(b"")
    with pytest.raises(KittiDataError, match=rf"^{path}: empty"):
        read_velodyne(path)
    bad = pts.copy()
    bad[7, 2] = np.nan
    bad.tofile(path)
    with pytest.raises(KittiDataError, match=rf"^{path}: 1 point\(s\) with NaN"):
        read_velodyne(path)
    with pytest.raises(KittiDataError, match="no such"):
        read_velodyne(tmp_path / "absent.bin")


def test_png_size(tmp_path):
    path = tmp_path / "img.png"
    for h, w in ((375, 1242), (1, 1), (370, 1224)):
        path.write_bytes(blank_png(h, w))
        assert png_size(path) == (h, w)
    path.write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + bytes(100))  # a JPEG header
    with pytest.raises(KittiDataError, match=rf"^{path}: not a PNG"):
        png_size(path)
    path.write_bytes(blank_png(10, 10)[:20])
    with pytest.raises(KittiDataError, match=rf"^{path}: not a PNG"):
        png_size(path)
    with pytest.raises(KittiDataError, match="no such image"):
        png_size(tmp_path / "absent.png")


def test_real_png_sizes(kitti_root):
    for path in sorted((kitti_root / "training" / "image_2").glob("*.png")):
        h, w = png_size(path)
        assert 300 < h < 400 and 1200 < w < 1300


def test_calibration_file_errors(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(calib_text())
    calib = Calibration(path)
    np.testing.assert_array_equal(calib.P2, np.reshape(CALIB["P2"], (3, 4)))
    np.testing.assert_array_equal(calib.R0_rect, np.reshape(CALIB["R0_rect"], (3, 3)))
    np.testing.assert_array_equal(calib.Tr_velo_to_cam, np.reshape(CALIB["Tr_velo_to_cam"], (3, 4)))
    saved = Calibration(calib.save(tmp_path / "saved.txt"))
    for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
        np.testing.assert_allclose(getattr(saved, name), getattr(calib, name), rtol=1e-12)
    np.testing.assert_allclose(saved.extra["P3"], np.reshape(CALIB["P3"], (3, 4)), rtol=1e-12)
    cases = [(calib_text(drop="R0_rect"), r"missing calibration key 'R0_rect'"),
             (calib_text(drop="P2"), r"missing calibration key 'P2'"),
             (calib_text(P2=CALIB["P2"][:11]), r"'P2' must have 12 values \(3x4\), got 11"),
             (calib_text(Tr_velo_to_cam=CALIB["Tr_velo_to_cam"] + [1.0]), r"must have 12 values"),
             (calib_text().replace("R0_rect: 0.9999128", "R0_rect: abc"), r":5: non-numeric value in 'R0_rect'"),
             (calib_text() + "P2: " + " ".join(["1"] * 12) + "\n", r"'P2' appears twice"),
             (calib_text(Tr_velo_to_cam=[0.0] * 12), r"singular"),
             (calib_text(P2=[float("nan")] * 12), r"non-finite"),
             ("", r"missing calibration key")]
    for text, message in cases:
        path.write_text(text)
        with pytest.raises(KittiDataError, match=rf"^{path}") as err:
            Calibration(path)
        assert err.match(message), (message, str(err.value))
    path.write_bytes(b"P2: \xff\xfe")
    with pytest.raises(KittiDataError, match=rf"^{path}: not a KITTI calibration"):
        Calibration(path)
    with pytest.raises(KittiDataError, match="no such calibration"):
        Calibration(tmp_path / "absent.txt")
    # the tracking benchmark's spellings
    path.write_text(calib_text().replace("R0_rect:", "R_rect").replace("Tr_velo_to_cam:", "Tr_velo_cam"))
    np.testing.assert_array_equal(Calibration(path).R0_rect, calib.R0_rect)


def make_tree(root: Path, frames=("000000", "000001"), labels=True, images=True) -> Path:
    split = root / "training"
    for name in ("velodyne", "calib") + (("label_2",) if labels else ()) + (("image_2",) if images else ()):
        (split / name).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(6)
    for fid in frames:
        rng.normal(size=(50, 4)).astype(np.float32).tofile(split / "velodyne" / f"{fid}.bin")
        (split / "calib" / f"{fid}.txt").write_text(calib_text())
        if images:
            (split / "image_2" / f"{fid}.png").write_bytes(blank_png(*IMAGE))
        if labels:
            (split / "label_2" / f"{fid}.txt").write_text(
                "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n"
                "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n")
    return root


def test_detection_dataset_layouts_and_errors(tmp_path):
    root = make_tree(tmp_path / "k")
    ds = KittiDetection(root)
    assert len(ds) == 2 and ds.frame_ids == ["000000", "000001"]
    item = ds[1]
    assert item["frame_id"] == "000001" and item["image_size"] == IMAGE
    assert item["points"].shape == (50, 4) and item["points"].dtype == np.float32
    assert list(item["gt_names"]) == ["Car"] and item["gt_boxes"].shape == (1, 7)
    assert len(item["annotation"]["name"]) == 2
    np.testing.assert_allclose(item["gt_boxes"][0, 3:6], [3.64, 1.67, 1.65])
    assert ds[-1]["frame_id"] == "000001"
    with pytest.raises(IndexError):
        ds[2]
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "val.txt").write_text("000001\n\n")
    assert KittiDetection(root, imageset="val").frame_ids == ["000001"]
    (root / "ImageSets" / "bad.txt").write_text("000001\n000009\n")
    with pytest.raises(KittiDataError, match="missing, e.g. 000009.bin"):
        KittiDetection(root, imageset="bad")
    with pytest.raises(KittiDataError, match=r"ImageSets/train.txt: no such image set"):
        KittiDetection(root, imageset="train")
    with pytest.raises(KittiDataError, match="root folder not found(.|\n)*expected KITTI object layout"):
        KittiDetection(tmp_path / "nowhere")
    with pytest.raises(KittiDataError, match="testing: split folder not found"):
        KittiDetection(root, split="testing")
    with pytest.raises(KittiDataError, match="velodyne_reduced: folder not found"):
        KittiDetection(root, velodyne="velodyne_reduced")
    with pytest.raises(ValueError, match="velodyne must be"):
        KittiDetection(root, velodyne="lidar")
    shutil.rmtree(root / "training" / "image_2")
    with pytest.raises(KittiDataError, match=r"image_2: folder not found \(pass image_size"):
        KittiDetection(root)
    assert KittiDetection(root, image_size=IMAGE)[0]["image_size"] == IMAGE
    shutil.rmtree(root / "training" / "calib")
    with pytest.raises(KittiDataError, match=r"calib: folder not found(.|\n)*ROOT/<split>/calib"):
        KittiDetection(root, image_size=IMAGE)
    # unlabelled split: no annotation keys; a broken frame names its file
    root2 = make_tree(tmp_path / "u", labels=False)
    item = KittiDetection(root2)[0]
    assert "annotation" not in item and "gt_boxes" not in item
    (root2 / "training" / "velodyne" / "000001.bin").write_bytes(b"\x00" * 17)
    with pytest.raises(KittiDataError, match=r"000001.bin: 17 bytes"):
        KittiDetection(root2)[1]


def test_write_detections_round_trip(tmp_path):
    calib = default_calibration()
    rng = np.random.default_rng(7)
    boxes = random_boxes(rng, 20)
    boxes[:, 0] = np.abs(boxes[:, 0]) + 5
    names = rng.choice(["Car", "Pedestrian", "Cyclist"], 20)
    scores = rng.random(20)
    path = write_detections(tmp_path / "000000.txt", boxes, names, scores, calib, IMAGE)
    ann = read_label(path, with_score=True)
    assert list(ann["name"]) == list(names)
    np.testing.assert_allclose(ann["score"], scores, atol=1e-4)
    np.testing.assert_array_equal(ann["truncated"], -1.0)
    np.testing.assert_array_equal(ann["occluded"], -1)
    back = boxes_camera_to_lidar(ann["location"], ann["dimensions"], ann["rotation_y"], calib)
    np.testing.assert_allclose(back[:, :6], boxes[:, :6], atol=2e-4)
    np.testing.assert_allclose(wrap_angle(back[:, 6] - boxes[:, 6]), 0, atol=2e-4)
    np.testing.assert_allclose(ann["bbox"], boxes_to_image_bbox(boxes, calib, IMAGE), atol=1e-4)
    alpha = observation_angle(ann["location"], ann["rotation_y"])
    np.testing.assert_allclose(wrap_angle(ann["alpha"] - alpha), 0, atol=2e-4)
    # alpha is the heading relative to the viewing ray: zero for a car seen side-on straight ahead
    np.testing.assert_allclose(observation_angle([[0.0, 1.6, 20.0]], [0.0]), [0.0])
    np.testing.assert_allclose(observation_angle([[20.0, 1.6, 20.0]], [0.0]), [-math.pi / 4])
    empty = write_detections(tmp_path / "000001.txt", np.zeros((0, 7)), [], [], calib, IMAGE)
    assert empty.read_text() == "" and len(read_label(empty)["name"]) == 0
    with pytest.raises(ValueError, match="unknown KITTI object type"):
        write_detections(tmp_path / "x.txt", boxes[:1], ["Bus"], [0.5], calib, IMAGE)
    with pytest.raises(ValueError, match="disagree"):
        write_detections(tmp_path / "x.txt", boxes[:2], ["Car"], [0.5], calib, IMAGE)


# --------------------------------------------------------------------------------------------
# property tests: random bytes and truncated files never escape as anything but a named ValueError


def _valid_label() -> bytes:
    ann = empty_annotation(2)
    ann["name"][:] = ["Car", "Pedestrian"]
    ann["bbox"][:] = [[10, 20, 30, 40], [50, 60, 70, 80]]
    ann["dimensions"][:] = [[1.5, 1.6, 3.9], [1.7, 0.6, 0.8]]
    ann["location"][:] = [[1, 1.6, 20], [-2, 1.6, 10]]
    return ("".join(f"{n} 0.00 0 0.1 {' '.join(map(str, b))} {' '.join(map(str, d))} {' '.join(map(str, l))} 0.2\n"
                    for n, b, d, l in zip(ann["name"], ann["bbox"], ann["dimensions"], ann["location"]))).encode()


def _check_velodyne(out):
    assert out.dtype == np.float32 and out.ndim == 2 and out.shape[1] == 4 and len(out) > 0
    assert np.isfinite(out).all()


def _check_calib(out):
    assert np.isfinite(out.P2).all() and out.P2.shape == (3, 4)
    p = out.rect_to_lidar(out.lidar_to_rect(np.zeros((1, 3))))
    assert p.shape == (1, 3)


def _check_png(out):
    assert len(out) == 2 and all(isinstance(v, int) and v > 0 for v in out)


def _check_label(out):
    n = len(out["name"])
    assert out["bbox"].shape == (n, 4) and out["location"].shape == (n, 3)


READERS = {"velodyne": (read_velodyne, _check_velodyne, lambda: np.arange(64, dtype=np.float32).tobytes()),
           "calib": (Calibration, _check_calib, lambda: calib_text().encode()),
           "png": (png_size, _check_png, lambda: blank_png(375, 1242)),
           "label": (read_label, _check_label, _valid_label)}

PROPERTY = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _outcome(reader, check, path):
    try:
        out = reader(path)
    except ValueError as err:
        assert str(err).startswith(str(path)), str(err)
        return
    check(out)


@pytest.mark.parametrize("kind", sorted(READERS))
@PROPERTY
@given(data=st.binary(max_size=400))
def test_readers_on_random_bytes(tmp_path, kind, data):
    reader, check, _ = READERS[kind]
    path = tmp_path / f"fuzz.{kind}"
    path.write_bytes(data)
    _outcome(reader, check, path)


@pytest.mark.parametrize("kind", sorted(READERS))
@PROPERTY
@given(cut=st.floats(0, 1), flip=st.integers(0, 2 ** 16), byte=st.integers(0, 255))
def test_readers_on_truncated_or_corrupted_files(tmp_path, kind, cut, flip, byte):
    reader, check, valid = READERS[kind]
    data = bytearray(valid())
    data = data[:int(len(data) * cut)]
    if data and flip % 2:
        data[flip % len(data)] = byte
    path = tmp_path / f"cut.{kind}"
    path.write_bytes(bytes(data))
    _outcome(reader, check, path)


@PROPERTY
@given(tokens=st.lists(st.sampled_from(["P2:", "R0_rect:", "Tr_velo_to_cam:", "1", "0", "-1e308", "1e308", "nan",
                                        "x", "\n", "2.5", "R_rect"]), max_size=60))
def test_calibration_on_token_soup(tmp_path, tokens):
    path = tmp_path / "soup.txt"
    path.write_text(" ".join(tokens))
    _outcome(Calibration, _check_calib, path)
