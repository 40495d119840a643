"""Where a detector loses objects: per class, the recall of its proposals (PointRCNN's stage 1,
the single stage's candidates) and of its final detections on test or validation frames.

    python scripts/det_recall.py CHECKPOINT [--frames 30] [--iou 0.5] [--min-points 5] [--split test] [--json]
    python scripts/det_recall.py CHECKPOINT --proposal-ap [--frames 100] [--split val]

For every ground-truth box of a detected class with at least ``--min-points`` of the frame's
sampled points inside it: whether a proposal of its class (PointRCNN: a stage-1 proposal; the
single stage: the box of any candidate, before the score threshold and NMS, labelled with its
best class) and whether a final detection of its class overlaps it with 3D IoU >= ``--iou``;
also the median number of points on those objects and the proposals per frame of each class.
Frames: the checkpoint's own ``--split`` (``test`` or ``val``; ``data`` section of its config),
the first ``--frames`` of them.

``--proposal-ap`` scores PointRCNN's stage-1 proposals as if they were the final detections
(3D AP_R40 of the devkit evaluation, ``pointenet detect eval``'s keys): each class's proposals
after a rotated BEV NMS at the detector's ``rcnn.nms_thresh``, scored by their stage-1 score, the
best ``rcnn.max_detections`` of the frame kept (the single stage's ``nms_per_class``); what a
one-stage point-based detector on the same features and training budget would report, against
which stage 2's gain is measured.
"""

from __future__ import annotations

import argparse
import json
import statistics

import torch


def recall(model, ds, frames: int = 30, iou_min: float = 0.5, min_points: int = 5) -> dict:
    """Per-class recall of ``model`` (eval mode; PointRCNN's ``_stage1`` / ``proposals``, or the
    single stage's candidate boxes from ``head``) on the first ``frames`` frames of the scenes
    data set ``ds``."""
    from pointenet.models.detector.detector import point_boxes
    from pointenet.ops.boxes import iou_3d, points_in_boxes_index
    from pointenet.tasks.detection import collate, gt_labels

    classes = list(model.classes)
    two_stage, single_stage = hasattr(model, "proposals"), hasattr(model, "head")
    staged = two_stage or single_stage
    stats = {c: {"objects": 0, "points": [], "proposal_recall": 0, "detection_recall": 0, "proposals": 0}
             for c in classes}

    def hit(gt_box, boxes, labels, k) -> bool:
        return bool(len(boxes)) and bool(((iou_3d(gt_box[None], boxes)[0] >= iou_min) & (labels == k)).any())

    n = min(frames, len(ds))
    for i in range(n):
        batch = collate([ds[i]])
        pts, gt = batch["points"], batch["gt_boxes"][0].float()
        labels = gt_labels(batch["gt_names"][0], classes)
        with torch.no_grad():
            det = model(pts)[0]
            if two_stage:
                _, _, cls, reg = model._stage1(pts)
                prop, _, plab = model.proposals(pts[0, :, :3], cls[0], reg[0])
            elif single_stage:
                h = model.head(pts)
                plab = h["cls"][0].argmax(-1)
                prop = point_boxes(model.coder, h["xyz"][0].float(), h["reg"][0].float(), model.mean_sizes[plab])
        inside = points_in_boxes_index(pts[0, :, :3], gt) if len(gt) else None
        for k, c in enumerate(classes):
            if staged:
                stats[c]["proposals"] += int((plab == k).sum())
        for j in range(len(gt)):
            k = int(labels[j])
            count = int((inside == j).sum())
            if k < 0 or count < min_points:
                continue
            s = stats[classes[k]]
            s["objects"] += 1
            s["points"].append(count)
            if staged:
                s["proposal_recall"] += hit(gt[j], prop, plab, k)
            s["detection_recall"] += hit(gt[j], det["boxes"], det["labels"], k)
    out = {}
    for c, s in stats.items():
        m = max(s["objects"], 1)
        out[c] = {"objects": s["objects"], "median_points": statistics.median(s["points"]) if s["points"] else 0,
                  "proposal_recall": s["proposal_recall"] / m if staged else None,
                  "detection_recall": s["detection_recall"] / m,
                  "proposals_per_frame": s["proposals"] / n if staged else None}
    return {"frames": n, "iou": iou_min, "min_points": min_points, "classes": out}


class StageOne(torch.nn.Module):
    """A PointRCNN ``model`` whose detections are its stage-1 proposals (see the module docstring):
    ``forward(points [B, N, 3+])`` -> one ``{boxes [D, 7], scores [D], labels [D], seg_scores [N],
    dse_scores}`` per frame."""

    def __init__(self, model):
        super().__init__()
        self.model, self.classes, self.rpn_cfg = model, model.classes, model.rpn_cfg

    @torch.no_grad()
    def forward(self, points: torch.Tensor) -> list[dict]:
        from pointenet.models.detector.single_stage import nms_per_class

        m, c = self.model, self.model.rcnn_cfg
        _, plug, cls, reg = m._stage1(points)
        dse, out = m.dse_scores(plug), []
        for b in range(len(points)):
            boxes, scores, labels = m.proposals(points[b, :, :3], cls[b], reg[b])
            keep = nms_per_class(boxes, scores, labels, c["nms_thresh"], int(c["max_detections"]))
            out.append({"boxes": boxes[keep], "scores": scores[keep], "labels": labels[keep],
                        "seg_scores": cls[b].sigmoid().max(-1).values,
                        "dse_scores": dse[b] if dse is not None else None})
        return out


def proposal_ap(model, ds, frames: int = 100) -> dict:
    """``pointenet detect eval``'s AP keys (floats only) of ``StageOne(model)`` on the first
    ``frames`` frames of ``ds``."""
    from torch.utils.data import DataLoader, Subset

    from pointenet.tasks.detection import collate, evaluate

    sub = Subset(ds, range(min(frames, len(ds))))
    res = evaluate(StageOne(model).eval(), DataLoader(sub, batch_size=2, collate_fn=collate), sub)
    return {k: v for k, v in res.items() if isinstance(v, float)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--iou", type=float, default=0.5)
    p.add_argument("--min-points", type=int, default=5)
    p.add_argument("--split", choices=("test", "val"), default="test")
    p.add_argument("--json", action="store_true")
    p.add_argument("--proposal-ap", action="store_true", help="AP of PointRCNN's stage-1 proposals as detections")
    a = p.parse_args(argv)
    from pointenet.data.build import build_split
    from pointenet.engine.checkpoint import open_model

    model, ckpt, _ = open_model(a.checkpoint)
    if a.proposal_ap:
        if not hasattr(model, "proposals"):
            raise SystemExit("--proposal-ap needs a two-stage (pointrcnn) checkpoint")
        res = proposal_ap(model.eval(), build_split(ckpt["config"], a.split, None), a.frames)
        if a.json:
            print(json.dumps(res))
            return 0
        print(f"stage-1 proposals as detections, {a.frames} {a.split} frames, 3D AP_R40 (%)\n")
        print("| Car easy / mod. / hard | Car BEV mod. | Ped. mod. | Cyc. mod. |\n| --- | --- | --- | --- |")
        print(f"| {res['car_3d_easy']:.2f} / {res['car_3d_moderate']:.2f} / {res['car_3d_hard']:.2f} | "
              f"{res['car_bev_moderate']:.2f} | {res['ped_3d_moderate']:.2f} | {res['cyc_3d_moderate']:.2f} |")
        return 0
    res = recall(model, build_split(ckpt["config"], a.split, None), a.frames, a.iou, a.min_points)
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{res['frames']} {a.split} frames, 3D IoU >= {res['iou']}, objects with >= {res['min_points']} points\n")
    print("| class | objects | median points | proposal recall | detection recall | proposals / frame |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    fmt = lambda v, f: "–" if v is None else f.format(v)  # noqa: E731
    for c, s in res["classes"].items():
        print(f"| {c} | {s['objects']} | {s['median_points']:.0f} | {fmt(s['proposal_recall'], '{:.2f}')} | "
              f"{s['detection_recall']:.2f} | {fmt(s['proposals_per_frame'], '{:.1f}')} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
