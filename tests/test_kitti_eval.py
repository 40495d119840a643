"""KITTI detection AP (pointenet.metrics.kitti): oracles, hand-computed cases, ignore rules, CLI.

The scenes are simulated here: boxes in front of a KITTI-like camera with per-class sizes, their
2D boxes the projections of the 3D boxes (clipped to the image), truncation from the clipping.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from pointenet.data.kitti_label import DIFFICULTIES, empty_annotation, write_label
from pointenet.metrics.kitti import (box_overlaps, evaluate_folder, get_thresholds, image_box_overlap,
                                     kitti_eval)

SHARED_KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"

# KITTI-like left colour camera (P2 of the object benchmark, rounded) and image size.
FOCAL, CU, CV = 721.54, 609.56, 172.85
WIDTH, HEIGHT = 1242, 375
# mean (h, w, l) and the relative spread of each class's box
SIZES = {"Car": (1.53, 1.63, 3.88), "Van": (2.21, 1.90, 5.08), "Truck": (3.25, 2.59, 10.1),
         "Pedestrian": (1.76, 0.66, 0.84), "Person_sitting": (1.27, 0.59, 0.80),
         "Cyclist": (1.74, 0.60, 1.76)}
CLASS_P = {"Car": 0.42, "Van": 0.06, "Truck": 0.02, "Pedestrian": 0.25, "Person_sitting": 0.03,
           "Cyclist": 0.22}
LEVELS = ("easy", "moderate", "hard")
KEYS = ("3d_r40", "bev_r40", "bbox_r40", "3d_r11", "bev_r11", "bbox_r11")


# ----------------------------------------------------------------------------------- simulation

def corners_camera(loc, dims, ry):
    """``[8, 3]`` corners of a KITTI camera-frame box (bottom-centre ``loc``, dims h, w, l)."""
    h, w, l = dims
    x = np.array([l, l, -l, -l, l, l, -l, -l]) / 2
    z = np.array([w, -w, -w, w, w, -w, -w, w]) / 2
    y = np.array([0, 0, 0, 0, -h, -h, -h, -h])
    c, s = math.cos(ry), math.sin(ry)
    return np.stack([c * x + s * z + loc[0], y + loc[1], -s * x + c * z + loc[2]], 1)


def project_box(loc, dims, ry):
    """2D box (left, top, right, bottom) clipped to the image and the truncated share, or None."""
    pts = corners_camera(loc, dims, ry)
    if (pts[:, 2] < 0.5).any():
        return None
    u = FOCAL * pts[:, 0] / pts[:, 2] + CU
    v = FOCAL * pts[:, 1] / pts[:, 2] + CV
    full = np.array([u.min(), v.min(), u.max(), v.max()])
    clip = np.array([max(full[0], 0), max(full[1], 0), min(full[2], WIDTH - 1), min(full[3], HEIGHT - 1)])
    if clip[2] - clip[0] < 2 or clip[3] - clip[1] < 2:
        return None
    area = (full[2] - full[0]) * (full[3] - full[1])
    trunc = 1 - (clip[2] - clip[0]) * (clip[3] - clip[1]) / area
    return clip, float(np.clip(trunc, 0, 1))


def _annotation(rows):
    ann = empty_annotation(len(rows))
    for i, r in enumerate(rows):
        for k, v in r.items():
            ann[k][i] = v
    return ann


def simulate_gt(seed, n_frames, per_frame=(5, 11), dontcare=True, max_iou_2d=0.5):
    """Ground-truth annotations of ``n_frames`` simulated frames (seeded).

    Objects do not overlap in BEV, their 2D boxes overlap by at most ``max_iou_2d`` IoU; a few
    DontCare regions per frame (placed away from the objects) when ``dontcare``.
    """
    rng = np.random.default_rng(seed)
    names, probs = list(CLASS_P), np.array(list(CLASS_P.values()))
    frames = []
    for _ in range(n_frames):
        rows, boxes2d = [], []
        want = rng.integers(*per_frame)
        for _attempt in range(60):
            if len(rows) >= want:
                break
            name = names[rng.choice(len(names), p=probs)]
            h, w, l = np.array(SIZES[name]) * rng.uniform(0.9, 1.1, 3)
            z = rng.uniform(4, 45)
            x = rng.uniform(-0.55, 0.55) * z + rng.normal(0, 1)
            loc = np.array([x, 1.65 + rng.normal(0, 0.08), z])
            ry = rng.uniform(-math.pi, math.pi)
            proj = project_box(loc, (h, w, l), ry)
            if proj is None:
                continue
            box, trunc = proj
            if any(np.hypot(loc[0] - r["location"][0], loc[2] - r["location"][2])
                   < (math.hypot(l, w) + math.hypot(r["dimensions"][2], r["dimensions"][1])) / 2 + 0.3
                   for r in rows):
                continue
            if boxes2d and image_box_overlap(box[None], np.array(boxes2d)).max() > max_iou_2d:
                continue
            occ = int(rng.choice(4, p=[0.6, 0.22, 0.13, 0.05]))
            rows.append({"name": name, "truncated": round(trunc, 2), "occluded": occ,
                         "alpha": ry - math.atan2(x, z), "bbox": box, "dimensions": [h, w, l],
                         "location": loc, "rotation_y": ry})
            boxes2d.append(box)
        if dontcare:
            for _ in range(rng.integers(0, 3)):
                u0, v0 = rng.uniform(0, WIDTH - 80), rng.uniform(120, 220)
                box = np.array([u0, v0, u0 + rng.uniform(10, 70), v0 + rng.uniform(8, 30)])
                if boxes2d and image_box_overlap(box[None], np.array(boxes2d), 0).max() > 0.05:
                    continue
                rows.append({"name": "DontCare", "truncated": -1.0, "occluded": -1, "alpha": -10.0,
                             "bbox": box, "dimensions": [-1, -1, -1], "location": [-1000, -1000, -1000],
                             "rotation_y": -10.0})
        frames.append(_annotation(rows))
    return frames


def noisy_predictions(gt_annos, seed, sigma=0.3, miss=0.15, fp_rate=1.5, van_as_car=0.3):
    """Detections from ground truth: jittered boxes (2D boxes re-projected), misses, scores that
    favour good boxes, false positives, and some Vans reported as Cars (seeded)."""
    rng = np.random.default_rng(seed)
    out = []
    for gt in gt_annos:
        rows = []
        for i, name in enumerate(gt["name"]):
            if name == "DontCare" or rng.random() < miss:
                continue
            if name == "Van" and rng.random() < van_as_car:
                name = "Car"
            err = rng.normal(0, 1, 3)
            loc = gt["location"][i] + sigma * err * np.array([1.0, 0.3, 1.0])
            dims = gt["dimensions"][i] * np.exp(rng.normal(0, 0.3 * sigma, 3))
            ry = gt["rotation_y"][i] + rng.normal(0, 0.3 * sigma)
            proj = project_box(loc, dims, ry)
            if proj is None:
                continue
            score = float(np.clip(rng.uniform(0.2, 1.0) - 0.2 * np.abs(err).mean(), 0.01, 1.0))
            rows.append({"name": name, "alpha": -10.0, "bbox": proj[0], "dimensions": dims,
                         "location": loc, "rotation_y": ry, "score": score})
        for _ in range(rng.poisson(fp_rate)):
            name = ("Car", "Pedestrian", "Cyclist")[rng.integers(3)]
            dims = np.array(SIZES[name]) * rng.uniform(0.9, 1.1, 3)
            z = rng.uniform(5, 40)
            loc = np.array([rng.uniform(-0.5, 0.5) * z, 1.65, z])
            ry = rng.uniform(-math.pi, math.pi)
            proj = project_box(loc, dims, ry)
            if proj is None:
                continue
            rows.append({"name": name, "alpha": -10.0, "bbox": proj[0], "dimensions": dims,
                         "location": loc, "rotation_y": ry, "score": float(rng.uniform(0.01, 0.8))})
        out.append(_annotation(rows))
    return out


def gt_as_predictions(gt_annos, scores=None):
    out = []
    for k, gt in enumerate(gt_annos):
        keep = gt["name"] != "DontCare"
        dt = {key: np.asarray(v)[keep].copy() for key, v in gt.items()}
        dt["score"] = np.ones(keep.sum()) if scores is None else scores[k][: keep.sum()]
        out.append(dt)
    return out


def valid_counts(gt_annos, cls):
    """Number of ground-truth objects of ``cls`` that count at each level (devkit rules)."""
    counts = {}
    for level, (min_h, max_occ, max_trunc) in DIFFICULTIES.items():
        n = 0
        for gt in gt_annos:
            height = gt["bbox"][:, 3] - gt["bbox"][:, 1]
            n += int(((gt["name"] == cls) & (gt["occluded"] <= max_occ) & (gt["truncated"] <= max_trunc)
                      & (height > min_h)).sum())
        counts[level] = n
    return counts


def write_folder(folder, annos, with_score):
    folder.mkdir(parents=True, exist_ok=True)
    for i, ann in enumerate(annos):
        write_label(folder / f"{i:06d}.txt", ann, with_score=with_score)


def obj(name, bbox, loc=(0.0, 1.6, 20.0), dims=None, ry=0.0, trunc=0.0, occ=0, score=None):
    """One annotation row (2D box given; 3D box defaults to a class-sized box)."""
    row = {"name": name, "truncated": trunc, "occluded": occ, "alpha": 0.0, "bbox": bbox,
           "dimensions": SIZES.get(name, (1.5, 1.6, 3.9)) if dims is None else dims,
           "location": loc, "rotation_y": ry}
    if score is not None:
        row["score"] = score
    return row


# ------------------------------------------------------------------------------- literal oracle

def devkit_oracle(gt_annos, dt_annos, cls, metric, level, min_overlap):
    """A literal, loop-by-loop transcription of the devkit's ``eval_class`` (AP R11 and R40).

    Slow and simple on purpose; the overlaps come from :func:`box_overlaps`.
    """
    min_h, max_occ, max_trunc = DIFFICULTIES[level]
    neighbour = {"Car": "Van", "Pedestrian": "Person_sitting"}.get(cls, "")
    frames, n_gt, tp_scores = [], 0, []
    for gt, dt in zip(gt_annos, dt_annos):
        ig_gt, ig_det, dcs = [], [], []
        for i, name in enumerate(gt["name"]):
            height = gt["bbox"][i][3] - gt["bbox"][i][1]
            valid = 1 if name.lower() == cls.lower() else 0 if name.lower() == neighbour.lower() else -1
            ignore = gt["occluded"][i] > max_occ or gt["truncated"][i] > max_trunc or height <= min_h
            if valid == 1 and not ignore:
                ig_gt.append(0)
                n_gt += 1
            elif valid == 0 or (ignore and valid == 1):
                ig_gt.append(1)
            else:
                ig_gt.append(-1)
            if name.lower() == "dontcare":
                dcs.append(gt["bbox"][i])
        for j, name in enumerate(dt["name"]):
            height = abs(dt["bbox"][j][1] - dt["bbox"][j][3])
            ig_det.append(1 if height < min_h else 0 if name.lower() == cls.lower() else -1)
        ov = box_overlaps(gt, dt, metric)
        dc_ov = image_box_overlap(dt["bbox"], np.array(dcs).reshape(-1, 4), 0)
        frames.append((gt, dt, ig_gt, ig_det, ov, dc_ov))

    def statistics(frame, compute_fp, thresh):
        gt, dt, ig_gt, ig_det, ov, dc_ov = frame
        nd = len(dt["name"])
        assigned = [False] * nd
        below = [compute_fp and dt["score"][j] < thresh for j in range(nd)]
        tp = fp = fn = 0
        scores = []
        for i in range(len(gt["name"])):
            if ig_gt[i] == -1:
                continue
            det_idx, valid_det, max_ov, assigned_ignored = -1, -10000000.0, 0.0, False
            for j in range(nd):
                if ig_det[j] == -1 or assigned[j] or below[j]:
                    continue
                o, s = ov[j, i], dt["score"][j]
                if not compute_fp and o > min_overlap and s > valid_det:
                    det_idx, valid_det = j, s
                elif compute_fp and o > min_overlap and (o > max_ov or assigned_ignored) and ig_det[j] == 0:
                    max_ov, det_idx, valid_det, assigned_ignored = o, j, 1, False
                elif compute_fp and o > min_overlap and valid_det == -10000000.0 and ig_det[j] == 1:
                    det_idx, valid_det, assigned_ignored = j, 1, True
            if valid_det == -10000000.0 and ig_gt[i] == 0:
                fn += 1
            elif valid_det != -10000000.0 and (ig_gt[i] == 1 or ig_det[det_idx] == 1):
                assigned[det_idx] = True
            elif valid_det != -10000000.0:
                tp += 1
                scores.append(dt["score"][det_idx])
                assigned[det_idx] = True
        if compute_fp:
            for j in range(nd):
                if not (assigned[j] or ig_det[j] == -1 or ig_det[j] == 1 or below[j]):
                    fp += 1
            if metric == "bbox":
                for k in range(dc_ov.shape[1]):
                    for j in range(nd):
                        if assigned[j] or ig_det[j] in (-1, 1) or below[j]:
                            continue
                        if dc_ov[j, k] > min_overlap:
                            assigned[j] = True
                            fp -= 1
        return tp, fp, fn, scores

    for frame in frames:
        tp_scores += statistics(frame, False, 0.0)[3]
    # getThresholds, literally
    v = sorted(tp_scores, reverse=True)
    thresholds, current = [], 0.0
    for i, s in enumerate(v):
        l_rec = (i + 1) / n_gt
        r_rec = (i + 2) / n_gt if i < len(v) - 1 else l_rec
        if (r_rec - current) < (current - l_rec) and i < len(v) - 1:
            continue
        thresholds.append(s)
        current += 1 / 40.0
    precision = [0.0] * 41
    for t, thr in enumerate(thresholds):
        tp = fp = 0
        for frame in frames:
            a, b, _, _ = statistics(frame, True, thr)
            tp, fp = tp + a, fp + b
        precision[t] = tp / (tp + fp)
    for t in range(len(thresholds)):
        precision[t] = max(precision[t:])
    return (sum(precision[0::4]) / 11 * 100, sum(precision[1:]) / 40 * 100)
