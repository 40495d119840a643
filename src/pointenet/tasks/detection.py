"""3D object detection (PointRCNN + PointeNet): the batch, scene augmentation, the training loss,
detections as KITTI annotations, and KITTI AP_R40 evaluation (``pointenet detect predict`` writes
the result files of a whole split).

Metrics (AP in percent, KITTI devkit semantics, :func:`pointenet.metrics.kitti.kitti_eval`):
``car_3d_{easy,moderate,hard}`` (Car 3D AP_R40), ``ped_3d_moderate``, ``cyc_3d_moderate``,
``mean_3d_moderate`` (the mean over the three classes), ``car_bev_moderate``, the Car 3D moderate AP
by distance ``car_3d_mod_{0_20,20_40,40_inf}`` (ground truth outside the range is ignored like a
Van, detections outside it dropped), and the foreground segmentation IoU of stage 1 (``seg_iou``)
and of the plug-in's DSE (``dse_iou``; -1 without DSE).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from ..metrics.kitti import kitti_eval
from .common import to_model_device

PRIMARY = "car_3d_moderate"
LOG_METRICS = ("car_3d_moderate", "car_3d_easy", "car_3d_hard", "mean_3d_moderate", "ped_3d_moderate",
               "cyc_3d_moderate", "car_bev_moderate", "car_3d_mod_0_20", "car_3d_mod_20_40",
               "car_3d_mod_40_inf", "seg_iou", "dse_iou")
#: Distance ranges (metres, planar range of the box centre) of the per-distance Car AP.
RANGES = ((0.0, 20.0), (20.0, 40.0), (40.0, math.inf))
_SHORT = {"car": "car", "pedestrian": "ped", "cyclist": "cyc"}


def _core(model: nn.Module) -> nn.Module:
    """The detector itself under a DDP wrapper."""
    return getattr(model, "module", model)


def model_args(dataset) -> dict[str, Any]:
    """Model arguments that come from the data set: the detected classes."""
    return {"classes": list(dataset.classes)}


def dataset_info(dataset) -> dict[str, Any]:
    """What a checkpoint must remember of its training data to predict on its own."""
    return {"classes": list(dataset.classes)}


def collate(items: list[dict]) -> dict[str, Any]:
    """Frames -> batch: ``points [B, N, 4]`` float32 (frames with fewer points padded by repeating
    their points), ``gt_boxes`` / ``gt_names`` (lists, one ``[M_b, 7]`` tensor / array per frame),
    and the lists ``frame_id``, ``calib``, ``image_size``, ``annotation``."""
    n = max(len(it["points"]) for it in items)
    pts = [np.asarray(it["points"], np.float32) for it in items]
    pts = [p[np.arange(n) % len(p)] for p in pts]
    return {"points": torch.from_numpy(np.stack(pts)),
            "gt_boxes": [torch.as_tensor(np.asarray(it["gt_boxes"], np.float32)).reshape(-1, 7) for it in items],
            "gt_names": [np.asarray(it["gt_names"], dtype=object) for it in items],
            **{k: [it.get(k) for it in items] for k in ("frame_id", "calib", "image_size", "annotation")}}


def gt_labels(names, classes) -> torch.Tensor:
    """Class index of each ground-truth name (``-1`` for other types such as Van, ignored)."""
    lookup = {c: i for i, c in enumerate(classes)}
    return torch.tensor([lookup.get(str(n), -1) for n in names], dtype=torch.long)


# ------------------------------------------------------------------------------- augmentation


def augment_scene(points: torch.Tensor, boxes: list[torch.Tensor], train_cfg: dict[str, Any],
                  generator: torch.Generator | None = None):
    """The scene augmentations of ``train_cfg['augment']`` (PointRCNN's), per frame, in order:
    ``flip`` (mirror y with probability 1/2), ``rotate`` (about z, uniform in
    ``±rotate_range`` radians, default pi/4), ``scale`` (uniform in ``scale_range``, default
    [0.95, 1.05]). ``points [B, N, 3+]``, ``boxes`` one ``[M_b, 7]`` per frame -> the same, new tensors."""
    points, boxes = points.clone(), [b.clone() for b in boxes]
    B = points.shape[0]
    for name in train_cfg.get("augment", []):
        u = torch.rand(B, generator=generator).tolist()
        for b in range(B):
            p, bx = points[b], boxes[b]
            if name == "flip":
                if u[b] < 0.5:
                    p[:, 1] = -p[:, 1]
                    bx[:, 1], bx[:, 6] = -bx[:, 1], -bx[:, 6]
            elif name == "rotate":
                a = (2 * u[b] - 1) * float(train_cfg.get("rotate_range", math.pi / 4))
                c, s = math.cos(a), math.sin(a)
                for t in (p, bx):
                    x, y = t[:, 0].clone(), t[:, 1].clone()
                    t[:, 0], t[:, 1] = c * x - s * y, s * x + c * y
                bx[:, 6] = torch.remainder(bx[:, 6] + a + math.pi, 2 * math.pi) - math.pi
            elif name == "scale":
                lo, hi = train_cfg.get("scale_range", (0.95, 1.05))
                f = lo + (hi - lo) * u[b]
                p[:, :3] *= f
                bx[:, :6] *= f
            else:
                raise ValueError(f"unknown scene augmentation {name!r}; choose from flip, rotate, scale")
    return points, boxes


# ----------------------------------------------------------------------------------- training


def training_loss(model: nn.Module, batch: dict, train_cfg: dict[str, Any], generator: torch.Generator,
                  rows: slice = slice(None)) -> tuple[torch.Tensor, int, int]:
    """Total detection loss of one batch, with the stage-1 correctly segmented and labelled points.

    The whole batch is augmented, then only ``rows`` of it are used (a rank's share in
    distributed training)."""
    classes = _core(model).classes
    points, boxes = augment_scene(batch["points"], batch["gt_boxes"], train_cfg, generator)
    labels = [gt_labels(n, classes) for n in batch["gt_names"]]
    (points,) = to_model_device(model, points)
    idx = range(len(boxes))[rows]
    out = model(points[rows], [boxes[i] for i in idx], [labels[i] for i in idx])
    return out["loss"], int(out["seg_correct"]), max(int(out["seg_count"]), 1)


# ------------------------------------------------------------ detections -> KITTI annotations


def detections_to_annotation(boxes, names, scores, calib, image_size) -> dict[str, np.ndarray]:
    """One frame's LiDAR detections as a KITTI result annotation (the dict :func:`read_label`
    returns; what :func:`~pointenet.data.kitti.write_detections` writes): ``boxes [K, 7]``,
    ``names [K]``, ``scores [K]``."""
    from ..data.kitti import boxes_lidar_to_camera, boxes_to_image_bbox, observation_angle
    from ..data.kitti_label import empty_annotation

    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    ann = empty_annotation(len(boxes))
    if not len(boxes):
        return ann
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    ann.update(name=np.asarray(names, dtype=object), truncated=np.full(len(boxes), -1.0),
               occluded=np.full(len(boxes), -1, np.int64), alpha=observation_angle(loc, ry),
               bbox=boxes_to_image_bbox(boxes, calib, image_size), dimensions=dims, location=loc,
               rotation_y=ry, score=np.asarray(scores, np.float64).reshape(-1))
    return ann


def _numpy_detections(det: dict, classes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    boxes = det["boxes"].detach().cpu().double().numpy().reshape(-1, 7)
    names = np.array([classes[int(i)] for i in det["labels"].tolist()], dtype=object)
    return boxes, names, det["scores"].detach().cpu().double().numpy()


@torch.no_grad()
def predict(model: nn.Module, loader, progress: bool = False):
    """Yield ``(frame dict of the batch lists, boxes [K, 7], names [K], scores [K], det)`` per frame."""
    from tqdm import tqdm

    model.eval()
    classes = _core(model).classes
    for batch in tqdm(loader, desc="detect", leave=False, disable=not progress):
        (points,) = to_model_device(model, batch["points"])
        for i, det in enumerate(model(points)):
            frame = {k: v[i] for k, v in batch.items() if isinstance(v, list)}
            frame["points"] = batch["points"][i]
            yield (frame, *_numpy_detections(det, classes), det)


# --------------------------------------------------------------------------------- evaluation


def _planar_range(ann: dict) -> np.ndarray:
    loc = np.asarray(ann["location"], np.float64).reshape(-1, 3)
    return np.hypot(loc[:, 0], loc[:, 2])


def _in_range(gt: dict, dt: dict, lo: float, hi: float) -> tuple[dict, dict]:
    """Restrict Car evaluation to ``lo <= range < hi``: Car ground truth outside becomes Van (the
    ignored neighbour class), detections outside are dropped."""
    r = _planar_range(gt)
    out = {k: np.array(v, copy=True) for k, v in gt.items()}
    outside = (out["name"] == "Car") & ~((r >= lo) & (r < hi))
    out["name"][outside] = "Van"
    rd = _planar_range(dt)
    keep = (rd >= lo) & (rd < hi)
    return out, {k: np.asarray(v)[keep] for k, v in dt.items()}


class _SegIoU:
    """Foreground IoU of per-point scores (> 0.5) against the stage-1 targets, overall."""

    def __init__(self):
        self.inter = self.union = 0

    def update(self, scores: torch.Tensor, fg: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        valid = fg >= 0 if mask is None else (fg >= 0) & mask
        pred, true = (scores > 0.5) & valid, (fg == 1) & valid
        self.inter += int((pred & true).sum())
        self.union += int((pred | true).sum())

    def value(self) -> float:
        return self.inter / self.union if self.union else 0.0


def _seg_targets(points: torch.Tensor, boxes: torch.Tensor, names, classes, margin: float) -> torch.Tensor:
    from ..models.pointrcnn import point_targets

    return point_targets(points[:, :3].double(), boxes.double(), gt_labels(names, classes), margin)[0]


def _seg_bins() -> dict[str, tuple[float, float]]:
    return {f"{int(lo)}_{'inf' if math.isinf(hi) else int(hi)}": (lo, hi) for lo, hi in RANGES}


@torch.no_grad()
def evaluate(model: nn.Module, loader, dataset, progress: bool = False, **_) -> dict[str, Any]:
    """KITTI AP of the detector on a labelled split (see the module docstring for the keys); also
    ``ap`` (the whole :func:`kitti_eval` result), ``seg_iou_by_range`` / ``dse_iou_by_range``."""
    core = _core(model)
    classes, margin = core.classes, core.rpn_cfg["gt_margin"]
    gts, dts = [], []
    seg, dse = _SegIoU(), _SegIoU()
    seg_r = {k: _SegIoU() for k in _seg_bins()}
    dse_r = {k: _SegIoU() for k in _seg_bins()}
    has_dse = False
    for frame, boxes, names, scores, det in predict(model, loader, progress):
        if frame.get("annotation") is None:
            raise ValueError("this split has no labels (KITTI testing/): use 'pointenet detect predict'")
        gts.append(frame["annotation"])
        dts.append(detections_to_annotation(boxes, names, scores, frame["calib"], frame["image_size"]))
        fg = _seg_targets(frame["points"], frame["gt_boxes"], frame["gt_names"], classes, margin)
        rng = frame["points"][:, :2].norm(dim=1)
        seg.update(det["seg_scores"].cpu(), fg)
        for key, (lo, hi) in _seg_bins().items():
            seg_r[key].update(det["seg_scores"].cpu(), fg, (rng >= lo) & (rng < hi))
        if det.get("dse_scores") is not None:
            has_dse = True
            dse.update(det["dse_scores"].cpu(), fg)
            for key, (lo, hi) in _seg_bins().items():
                dse_r[key].update(det["dse_scores"].cpu(), fg, (rng >= lo) & (rng < hi))
    ap = kitti_eval(gts, dts, classes)
    out = {f"{_SHORT.get(c, c)}_3d_{d}": ap[c]["3d_r40"][d] for c in ap for d in ("easy", "moderate", "hard")}
    out["car_bev_moderate"] = ap["car"]["bev_r40"]["moderate"] if "car" in ap else 0.0
    out["mean_3d_moderate"] = float(np.mean([ap[c]["3d_r40"]["moderate"] for c in ap]))
    for key, (lo, hi) in _seg_bins().items():
        pairs = [_in_range(g, d, lo, hi) for g, d in zip(gts, dts)]
        car = kitti_eval([p[0] for p in pairs], [p[1] for p in pairs], ["Car"])["car"]
        out[f"car_3d_mod_{key}"] = car["3d_r40"]["moderate"]
    out.update(seg_iou=seg.value(), dse_iou=dse.value() if has_dse else -1.0, ap=ap,
               seg_iou_by_range={k: v.value() for k, v in seg_r.items()},
               dse_iou_by_range={k: v.value() for k, v in dse_r.items()} if has_dse else None)
    for key in LOG_METRICS:
        out.setdefault(key, 0.0)
    return out
