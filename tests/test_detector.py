"""The PointRCNN-style detector with the PointeNet plug-in: geometry against hand-computed oracles,
stage-1 targets against ``points_in_boxes``, the plug-in's row alignment, overfitting one simulated
frame, and ``pointenet detect train`` / ``detect predict`` end to end on tiny simulated data."""

import json
import math

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from pointenet.data.kitti_label import read_label
from pointenet.data.lidar_sim import write_simulated_kitti
from pointenet.data.scenes import SimulatedScenes, sample_points
from pointenet.data.spec import build_dataset
from pointenet.metrics.kitti import evaluate_folder
from pointenet.metrics.kitti import kitti_eval
from pointenet.models import create_model, load_preset
from pointenet.models.detector import (PointRCNN, boxes_from_canonical, boxes_to_canonical,
                                       canonical_transform, point_targets, sample_roi_points)
from pointenet.ops.boxes import points_in_boxes
from pointenet.tasks import detection as T
from conftest import run

#: A detector small enough to train in seconds on 1,024-point frames.
TINY = dict(
    num_points=1024,
    backbone=dict(npoints=(256, 64, 16, 8), radii=((0.4, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0)),
                  nsamples=((8, 16),) * 4, mlps=(((16, 32), (16, 32)), ((32, 64), (32, 64)), ((64, 64), (64, 64)),
                                                 ((64, 64), (64, 64))), fp_mlps=((32,), (32,), (64,), (64,))),
    rpn=dict(head_dim=32, pre_nms_train=256, post_nms_train=32, pre_nms_test=256, post_nms_test=32),
    rcnn=dict(num_points=32, local_dim=16, merge_dim=32, mlps=(32, 64), head_dims=(64,), roi_per_image=32))


def tiny(**kw) -> PointRCNN:
    torch.manual_seed(0)
    return create_model("pointrcnn", **{**TINY, **kw})


@pytest.fixture(scope="module")
def frame():
    """One simulated training frame (3 cars, 3 vans, 3 cyclists, a pedestrian), 1,024 points."""
    return SimulatedScenes("train", 1, 1024, frame_seed=3)[0]


# ------------------------------------------------------------------------------- geometry


def test_canonical_transform_matches_hand_rotation():
    roi = torch.tensor([[2.0, 1.0, 0.5, 4.0, 2.0, 1.5, math.pi / 2]])
    pts = torch.tensor([[[2.0, 3.0, 1.5], [3.0, 1.0, 0.5]]])
    # offsets (0, 2, 1) and (1, 0, 0) rotated by -90 degrees about z
    assert torch.allclose(canonical_transform(pts, roi), torch.tensor([[[2.0, 0.0, 1.0], [0.0, -1.0, 0.0]]]),
                          atol=1e-6)
    g = torch.Generator().manual_seed(0)
    rois = torch.rand(5, 7, generator=g, dtype=torch.float64) * 10
    pts = torch.rand(5, 9, 3, generator=g, dtype=torch.float64) * 10
    for r, p, got in zip(rois, pts, canonical_transform(pts, rois)):
        c, s = math.cos(r[6]), math.sin(r[6])
        rot = torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)  # R_z(-yaw)
        assert torch.allclose(got, (p - r[:3]) @ rot.T, atol=1e-10)


def test_canonical_boxes_round_trip_and_inside_test():
    g = torch.Generator().manual_seed(1)
    rois = torch.cat([torch.rand(6, 3, generator=g) * 20, torch.rand(6, 3, generator=g) + 1,
                      (torch.rand(6, 1, generator=g) - 0.5) * 6], 1).double()
    boxes = rois + torch.randn(6, 7, generator=g).double() * 0.3
    boxes[:, 3:6] = boxes[:, 3:6].abs()
    local = boxes_to_canonical(boxes, rois)
    back = boxes_from_canonical(local, rois)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    assert torch.allclose(torch.cos(back[:, 6] - boxes[:, 6]), torch.ones(6, dtype=torch.float64), atol=1e-9)
    # a point is inside a box exactly when its canonical coordinates are within the half sizes
    pts = torch.rand(400, 3, generator=g).double() * 22 - 1
    inside = points_in_boxes(pts, rois)
    local_pts = canonical_transform(pts.expand(6, -1, -1), rois)
    assert torch.equal(inside.T, (local_pts.abs() <= rois[:, None, 3:6] / 2 + 1e-5).all(-1))


def test_stage1_targets_match_points_in_boxes():
    g = torch.Generator().manual_seed(2)
    boxes = torch.tensor([[5.0, 0.0, -0.9, 3.9, 1.6, 1.5, 0.3], [12.0, 3.0, -0.9, 0.8, 0.6, 1.7, -1.0],
                          [20.0, -4.0, -0.6, 5.0, 1.9, 2.2, 2.0], [30.0, 1.0, -0.9, 1.8, 0.6, 1.7, 0.1]],
                         dtype=torch.float64)
    labels = torch.tensor([0, 1, -1, 2])  # the third is a Van: ignored
    near = boxes[:, None, :3] + (torch.rand(4, 300, 3, generator=g, dtype=torch.float64) - 0.5) \
        * (boxes[:, None, 3:6] + 1.0)                               # around each box, margins included
    pts = near.reshape(-1, 3)
    pts = torch.cat([pts, torch.rand(500, 3, generator=g, dtype=torch.float64) * 40 - 5])
    fg, cls, box = point_targets(pts, boxes, labels, margin=0.2)
    inside = points_in_boxes(pts, boxes)
    target = labels >= 0
    assert torch.equal(fg == 1, inside[:, target].any(1))
    near = points_in_boxes(pts, boxes + torch.tensor([0, 0, 0, 0.2, 0.2, 0.2, 0], dtype=torch.float64))
    expected_ignore = (near[:, target].any(1) | inside[:, ~target].any(1)) & ~inside[:, target].any(1)
    assert torch.equal(fg == -1, expected_ignore)
    assert torch.equal(fg == 0, ~(fg == 1) & ~expected_ignore)
    hit = fg == 1
    assert torch.equal(cls[hit], labels[box[hit]]) and (cls[~hit] == -1).all()
    assert inside[hit.nonzero().squeeze(1), box[hit]].all()


def test_roi_point_sampling():
    mask = torch.zeros(50, 3, dtype=torch.bool)
    mask[[4, 9, 17], 0] = True          # 3 points inside: repeated
    mask[:40, 2] = True                 # 40 inside: a subset without repeats
    idx, empty = sample_roi_points(mask, 8, torch.Generator().manual_seed(0))
    assert idx.shape == (3, 8) and empty.tolist() == [False, True, False]
    assert set(idx[0].tolist()) == {4, 9, 17}
    assert len(set(idx[2].tolist())) == 8 and (idx[2] < 40).all()


def test_sampling_keeps_far_points_up_to_half_the_budget():
    pts = np.zeros((1000, 4), np.float32)
    pts[:100, 0] = 50.0                                             # 100 far points
    idx = sample_points(pts, 400, np.random.default_rng(0))
    assert len(idx) == 400 and len(set(idx.tolist())) == 400 and (pts[idx, 0] > 40).sum() == 100
    pts[:800, 0] = 50.0                                             # 800 far: capped at 200
    assert (pts[sample_points(pts, 400, np.random.default_rng(0)), 0] > 40).sum() == 200
    idx = sample_points(pts[:30], 64, np.random.default_rng(0))     # fewer: all, then repeats
    assert len(idx) == 64 and set(idx.tolist()) == set(range(30))


def test_simulated_splits_are_deterministic_and_disjoint():
    a = build_dataset("simulated", "val", 512, 0, val_size=2)
    b = build_dataset("simulated", "val", 512, 0, val_size=2)
    t = build_dataset("simulated", "train", 512, 0, train_size=1)
    assert np.array_equal(a[1]["points"], b[1]["points"])            # val frames: fixed sampling
    assert a[0]["points"].shape == (512, 4) and a.classes == ("Car", "Pedestrian", "Cyclist")
    assert not np.array_equal(a.frame(0)["gt_boxes"], t.frame(0)["gt_boxes"])


# ------------------------------------------------------------------------------- the network


def test_shapes_in_train_and_eval(frame):
    model = tiny()
    batch = T.collate([frame, frame])
    assert batch["points"].shape == (2, 1024, 4) and len(batch["gt_boxes"]) == 2
    labels = [T.gt_labels(n, model.classes) for n in batch["gt_names"]]
    model.train()
    out = model(batch["points"], batch["gt_boxes"], labels)
    assert {"loss", "rpn_cls", "rpn_reg", "rcnn_cls", "rcnn_reg", "plugin"} <= set(out)
    assert torch.isfinite(out["loss"]) and out["loss"].dim() == 0 and out["seg_count"] > 0
    model.eval()
    dets = model(batch["points"])
    assert len(dets) == 2
    for d in dets:
        k = len(d["scores"])
        assert d["boxes"].shape == (k, 7) and d["labels"].shape == (k,) and d["seg_scores"].shape == (1024,)
        assert ((d["scores"] >= 0) & (d["scores"] <= 1)).all() and (d["labels"] < 3).all()
    with pytest.raises(ValueError, match="gt_boxes"):
        model.train()(batch["points"])


class FakePlugin(nn.Module):
    """Per-point features that name their point: (x, y, z, index)."""

    out_channels = 4

    def forward(self, points):
        idx = torch.arange(points.shape[1], dtype=points.dtype).expand(points.shape[0], -1)
        return {"features": torch.cat([points[..., :3], idx.unsqueeze(-1)], -1), "dse": None}

    def min_points(self):
        return 1

    def loss(self, out, fg):
        return out["features"].sum() * 0.0


def test_plugin_features_are_concatenated_row_aligned(frame):
    real = tiny(plugin="mge", plugin_size="slim", plugin_args={"mge": {"num_points": 1024}})
    c_b = real.backbone.out_dim
    assert real.feature_dim == c_b + real.plugin.out_channels
    assert real.cls_head[0].linear.in_features == real.feature_dim == real.reg_head[0].linear.in_features
    assert real.refine.feat_dim == real.feature_dim
    model = tiny()
    model.plugin = FakePlugin()
    model.eval()
    pts = T.collate([frame])["points"]
    perm = torch.randperm(1024, generator=torch.Generator().manual_seed(0))
    feat, _ = model.point_features(pts)
    assert feat.shape == (1, 1024, c_b + 4)
    assert torch.equal(feat[0, :, c_b:c_b + 3], pts[0, :, :3])
    assert torch.equal(feat[0, :, -1], torch.arange(1024, dtype=feat.dtype))
    assert torch.allclose(feat[..., :c_b], model.backbone(pts))
    featp, _ = model.point_features(pts[:, perm])
    assert torch.equal(featp[0, :, c_b:c_b + 3], pts[0, perm, :3])


def test_overfits_one_simulated_frame(frame):
    """Loss falls by a wide margin and the frame's Car BEV AP_R40 (IoU 0.7) becomes high; the
    frame is evaluated 50 times over so that its 3 cars are more than the 40 recall slots need.
    250 steps, refinement heads without batch norm (``head_norm="none"``): so built, seeds 0-3 all
    reach BEV AP 100; with batch norm in the heads the result depends on the seed (seeds 0-3:
    25, 100, 100 and 100)."""
    model = tiny(head_norm="none")
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    batch = T.collate([frame])
    losses = []
    for _ in range(250):
        model.train()
        loss, ok, n = T.training_loss(model, batch, {"augment": []}, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-10:]) < 0.2 * np.mean(losses[:3])
    fr, boxes, names, scores, _ = next(T.predict(model, [batch]))
    dt = T.detections_to_annotation(boxes, names, scores, fr["calib"], fr["image_size"])
    ap = kitti_eval([fr["annotation"]] * 50, [dt] * 50, ["Car"])["car"]
    assert ap["bev_r40"]["moderate"] > 60.0
    assert T.evaluate(model, [batch], None)["seg_iou"] > 0.8


# ------------------------------------------------------------------------------- command line



def test_detect_train_predict_evaluate_end_to_end(capsys, tmp_path):
    cfg = load_preset("det-sim")
    cfg["model"].update({k: v for k, v in TINY.items()})
    cfg["data"].update(num_points=1024, train_size=2, val_size=1, test_size=1, cache=None)
    cfg["train"].update(epochs=2, batch_size=2)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(json.loads(json.dumps(cfg))))
    out = tmp_path / "run"
    code, text, err = run(capsys, "detect", "train", "--config", str(tmp_path / "tiny.yaml"), "--out", str(out),
                          "--no-progress", "--json")
    assert code == 0, err
    metrics = json.loads(text.strip().splitlines()[-1])
    assert metrics["task"] == "detection" and metrics["epochs"] == 2 and "test_car_3d_moderate" in metrics
    assert len((out / "log.csv").read_text().splitlines()) == 3
    root = tmp_path / "kitti"
    write_simulated_kitti(root, 3, seed=5)
    code, text, err = run(capsys, "detect", "predict", "--checkpoint", str(out / "best.pt"), "--data",
                          f"kitti:{root}", "--split", "training", "--out", str(tmp_path / "pred"), "--json",
                          "--no-progress")
    assert code == 0, err
    assert json.loads(text)["frames"] == 3
    files = sorted((tmp_path / "pred").glob("*.txt"))
    assert [f.stem for f in files] == ["000000", "000001", "000002"]
    for f in files:
        ann = read_label(f, with_score=True)
        assert ann["score"].shape == ann["name"].shape
    res = evaluate_folder(root / "training" / "label_2", tmp_path / "pred")
    assert set(res) == {"car", "pedestrian", "cyclist"} and 0 <= res["car"]["3d_r40"]["moderate"] <= 100
    code, text, err = run(capsys, "detect", "train", "--preset", "synthetic", "--out", str(tmp_path / "x"))
    assert code == 2 and "detect" in err


def test_info_reports_detector_parameters(capsys):
    code, text, _ = run(capsys, "info", "det-sim-mge-dse", "--json")
    info = json.loads(text)
    assert code == 0 and info["model"] == "pointrcnn" and info["input_shape"] == [1, 8192, 4]
    assert info["params"] > info["params_plugin"] > 0 and info["output_shape"][2] == 7


def test_per_class_proposals_keep_the_classes_an_agnostic_top_k_drops():
    """Hand-made stage-1 output: 6 points score high as Car (far apart, no NMS overlap), 2 points
    score lower as Pedestrian; with room for 4 proposals, the agnostic rule keeps only cars, the
    per-class rule keeps 4 cars and both pedestrians, each labelled and scored by its own class."""
    xyz = torch.tensor([[10.0 * i, 0.0, -1.0] for i in range(8)])
    logit = torch.full((8, 3), -6.0)
    logit[:6, 0] = torch.linspace(3.0, 2.0, 6)         # cars, best first
    logit[6:, 1] = torch.tensor([1.0, 0.5])            # pedestrians, below every car
    results = {}
    for mode in ("agnostic", "per_class"):
        model = tiny(rpn=dict(TINY["rpn"], post_nms_test=4, proposal_nms=mode)).eval()
        reg = torch.zeros(8, model.coder.code_size)
        boxes, scores, labels = model.proposals(xyz, logit, reg)
        results[mode] = (boxes, scores, labels)
    _, s, lab = results["agnostic"]
    assert lab.tolist() == [0, 0, 0, 0] and torch.allclose(s, logit[:4, 0].sigmoid())
    boxes, s, lab = results["per_class"]
    assert lab.tolist() == [0, 0, 0, 0, 1, 1]
    assert torch.allclose(s, torch.cat([logit[:4, 0], logit[6:, 1]]).sigmoid())
    # a pedestrian proposal has the pedestrian's mean size (zero code: the mean size itself)
    assert torch.allclose(boxes[4:, 3:6], torch.tensor([[0.8, 0.6, 1.73]] * 2), atol=1e-4)
    with pytest.raises(ValueError, match="proposal_nms"):
        tiny(rpn=dict(TINY["rpn"], proposal_nms="both"))
