"""KITTI detection AP (pointenet.metrics.kitti): oracles, hand-computed cases, ignore rules, CLI.

The scenes are simulated here: boxes in front of a KITTI-like camera with per-class sizes, their
2D boxes the projections of the 3D boxes (clipped to the image), truncation from the clipping.
"""

import hashlib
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


def noisy_predictions(gt_annos, seed, sigma=0.3, miss=0.15, fp_rate=1.5, van_as_car=0.3, dup=0.05,
                      wrong_class=0.05, round_scores=None):
    """Detections from ground truth: jittered boxes (2D boxes re-projected), misses, scores that
    favour good boxes, duplicates, false positives, some Vans reported as Cars and some objects
    given another class (seeded)."""
    rng = np.random.default_rng(seed)
    out = []
    for gt in gt_annos:
        rows = []
        for i, name in enumerate(gt["name"]):
            if name == "DontCare" or rng.random() < miss:
                continue
            if name == "Van" and rng.random() < van_as_car:
                name = "Car"
            if rng.random() < wrong_class:
                name = ("Car", "Pedestrian", "Cyclist", "Van")[rng.integers(4)]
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
            if rng.random() < dup:
                rows.append(dict(rows[-1], score=score * rng.uniform(0.5, 1.0)))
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
        ann = _annotation(rows)
        if round_scores is not None:
            ann["score"] = np.round(ann["score"], round_scores)
        out.append(ann)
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


def evaluate(gt_rows, dt_rows, classes=("Car", "Pedestrian", "Cyclist")):
    """kitti_eval of per-frame lists of :func:`obj` rows."""
    gt = [_annotation(rows) for rows in gt_rows]
    dt = [_annotation(rows) for rows in dt_rows]
    return kitti_eval(gt, dt, classes)


def assert_all(result, value, classes=None, keys=KEYS, levels=LEVELS):
    for cls in classes or result:
        for key in keys:
            for level in levels:
                assert result[cls][key][level] == pytest.approx(value, abs=1e-9), (cls, key, level)


def car_row(u, score=None, name="Car", height=60.0, z=None, **kw):
    """A car whose 2D box starts at column ``u`` (boxes 100 px apart never overlap) and whose
    3D box sits at a matching, distinct place; ``height`` is the 2D box height in pixels."""
    z = 10.0 + u / 10 if z is None else z
    return obj(name, [u, 150.0, u + 80.0, 150.0 + height], loc=(u / 20, 1.6, z), score=score, **kw)


# --------------------------------------------------------------------------------------- tests

def test_image_box_overlap_by_hand():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[5.0, 0.0, 15.0, 10.0], [10.0, 0.0, 20.0, 10.0], [2.0, 2.0, 4.0, 4.0]])
    assert np.allclose(image_box_overlap(a, b), [[50 / 150, 0.0, 4 / 100]])
    assert np.allclose(image_box_overlap(a, b, 0), [[0.5, 0.0, 0.04]])  # over a's area
    assert np.allclose(image_box_overlap(a, b, 1), [[0.5, 0.0, 1.0]])   # over b's area
    assert image_box_overlap(a, np.zeros((0, 4))).shape == (1, 0)


def test_box_overlaps_follow_the_devkit_conventions():
    """BEV footprint rotated as in the devkit (heading (cos ry, -sin ry) in camera x-z); the 3D box
    spans y-h..y.  Shapely (test-only) gives the exact polygon oracle for random pairs."""
    shapely = pytest.importorskip("shapely.geometry")
    gt = _annotation([obj("Car", [0, 0, 10, 10], loc=(1.0, 1.6, 20.0), dims=(1.5, 1.6, 4.0), ry=math.pi / 2)])
    shifted = lambda **kw: _annotation([obj("Car", [0, 0, 10, 10], score=1.0, **kw)])  # noqa: E731
    # ry = pi/2 heads along -z: half a length along z leaves 1/3 IoU, along x (w = 1.6 < 2) none
    d = shifted(loc=(1.0, 1.6, 22.0), dims=(1.5, 1.6, 4.0), ry=math.pi / 2)
    assert box_overlaps(gt, d, "bev")[0, 0] == pytest.approx(1 / 3)
    assert box_overlaps(gt, d, "3d")[0, 0] == pytest.approx(1 / 3)
    d = shifted(loc=(3.0, 1.6, 20.0), dims=(1.5, 1.6, 4.0), ry=math.pi / 2)
    assert box_overlaps(gt, d, "bev")[0, 0] == 0.0
    # half the height lower (y grows downwards): the same footprint, 1/3 3D IoU
    d = shifted(loc=(1.0, 2.35, 20.0), dims=(1.5, 1.6, 4.0), ry=math.pi / 2)
    assert box_overlaps(gt, d, "bev")[0, 0] == pytest.approx(1.0)
    assert box_overlaps(gt, d, "3d")[0, 0] == pytest.approx(1 / 3)

    def footprint(x, z, l, w, ry):  # evaluate_object.cpp, toPolygon
        c, s = math.cos(ry), math.sin(ry)
        pts = [(l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)]
        return shapely.Polygon([(c * u + s * v + x, -s * u + c * v + z) for u, v in pts])

    rng = np.random.default_rng(3)
    n = 40
    gts = [obj("Car", [0, 0, 10, 10], loc=(rng.uniform(-2, 2), rng.uniform(1, 2), rng.uniform(18, 22)),
               dims=rng.uniform([1.2, 1.4, 3.0], [1.8, 2.0, 5.0]), ry=rng.uniform(-math.pi, math.pi))
           for _ in range(n)]
    gt = _annotation(gts)
    dt = _annotation([dict(r, score=1.0) for r in gts[::-1]])
    bev, iou3 = box_overlaps(gt, dt, "bev"), box_overlaps(gt, dt, "3d")
    assert (bev > 0).sum() > n  # not only the identical pairs overlap
    for j in range(n):
        for i in range(n):
            pg = footprint(gt["location"][i, 0], gt["location"][i, 2], gt["dimensions"][i, 2],
                           gt["dimensions"][i, 1], gt["rotation_y"][i])
            pd = footprint(dt["location"][j, 0], dt["location"][j, 2], dt["dimensions"][j, 2],
                           dt["dimensions"][j, 1], dt["rotation_y"][j])
            inter = pg.intersection(pd).area
            assert bev[j, i] == pytest.approx(inter / (pg.area + pd.area - inter), abs=1e-9)
            yg, yd, hg, hd = gt["location"][i, 1], dt["location"][j, 1], gt["dimensions"][i, 0], dt["dimensions"][j, 0]
            vol = inter * max(0.0, min(yg, yd) - max(yg - hg, yd - hd))
            union = pg.area * hg + pd.area * hd - vol
            assert iou3[j, i] == pytest.approx(vol / union, abs=1e-9)


def test_get_thresholds_one_per_recall_step():
    assert get_thresholds([0.3, 0.9, 0.5], 3).tolist() == [0.9, 0.5, 0.3]  # few objects: every score
    scores = np.linspace(1, 0, 400, endpoint=False)
    t = get_thresholds(scores, 400)
    assert len(t) == 41 and t[0] == scores[0] and t[-1] == scores[-1]
    # the k-th threshold sits at recall ~k/40: index ~10 k - 1
    idx = [int(np.flatnonzero(scores == v)[0]) for v in t]
    assert all(abs(i - (10 * k - 1)) <= 1 for k, i in enumerate(idx) if 0 < k < 40)
    # with fewer true positives than objects the recall never reaches 1
    assert len(get_thresholds(scores[:200], 400)) == 21
    assert len(get_thresholds([], 5)) == 0
    with pytest.raises(ValueError, match="num_gt"):
        get_thresholds([0.5], 0)


def test_ground_truth_as_predictions_scores_100():
    gt = simulate_gt(0, 80)
    for cls in ("Car", "Pedestrian", "Cyclist"):
        assert min(valid_counts(gt, cls).values()) >= 41, cls
    assert_all(kitti_eval(gt, gt_as_predictions(gt)), 100.0)
    rng = np.random.default_rng(1)
    varied = [rng.uniform(0.05, 1.0, len(g["name"])) for g in gt]
    assert_all(kitti_eval(gt, gt_as_predictions(gt, varied)), 100.0)


@pytest.mark.parametrize("n, r40, r11", [(1, 0.0, 100 / 11), (10, 22.5, 300 / 11), (40, 97.5, 1000 / 11),
                                         (41, 100.0, 100.0)])
def test_fewer_than_41_objects_cap_perfect_ap(n, r40, r11):
    """The devkit fills one recall slot per true positive: n <= 40 perfect detections give
    R40 = (n - 1) / 40 and R11 = ceil(n / 4) / 11 (module docstring)."""
    frames = [[car_row(100.0 * (i % 10), score=1.0 - i / 100) for i in range(k, min(k + 10, n))]
              for k in range(0, n, 10)]
    res = evaluate(frames, frames, ["Car"])
    assert_all(res, r40, keys=("3d_r40", "bev_r40", "bbox_r40"))
    assert_all(res, r11, keys=("3d_r11", "bev_r11", "bbox_r11"))


def test_hand_built_tp_fp_tp():
    """2 objects; detections TP (0.9), FP (0.8), TP (0.7).  Thresholds 0.9 and 0.7 (one per
    true positive); precisions 1 and 2/3 in slots 0 and 1: R40 = (2/3)/40, R11 = 1/11."""
    gt = [[car_row(0), car_row(300)]]
    dt = [[car_row(0, 0.9), car_row(600, 0.8), car_row(300, 0.7)]]
    res = evaluate(gt, dt, ["Car"])
    assert_all(res, 100 * (2 / 3) / 40, keys=("3d_r40", "bev_r40", "bbox_r40"))
    assert_all(res, 100 / 11, keys=("3d_r11", "bev_r11", "bbox_r11"))
    # FP first: precision 1/2 then 2/3, interpolated to 2/3 in both slots
    dt = [[car_row(600, 0.9), car_row(0, 0.8), car_row(300, 0.7)]]
    res = evaluate(gt, dt, ["Car"])
    assert_all(res, 100 * (2 / 3) / 40, keys=("3d_r40",))
    assert_all(res, 100 * (2 / 3) / 11, keys=("3d_r11",))
    # one of three objects found: its threshold sits in slot 0, which R40 excludes
    res = evaluate([[car_row(0), car_row(300), car_row(600)]], [[car_row(0, 0.9)]], ["Car"])
    assert_all(res, 0.0, keys=("3d_r40",))
    assert_all(res, 100 / 11, keys=("3d_r11",))
    # detections below the overlap threshold are false positives: 3D IoU of a box shifted by a
    # quarter length (0.6) fails 0.7, but the 2D boxes coincide
    shifted = car_row(300, 0.7)
    shifted["location"] = (shifted["location"][0], 1.6, shifted["location"][2] + 3.88 / 4)
    res = evaluate(gt, [[car_row(0, 0.9), car_row(600, 0.8), shifted]], ["Car"])
    assert res["car"]["bbox_r11"]["easy"] == pytest.approx(100 / 11)
    assert res["car"]["3d_r11"]["easy"] == pytest.approx(100 / 11)  # 1 TP of 2, precision 1 at slot 0
    assert res["car"]["3d_r40"]["easy"] == 0.0


BASE_GT = [car_row(0), car_row(300)]
BASE_DT = [car_row(0, 0.9), car_row(600, 0.8), car_row(300, 0.7)]
BASE_R40 = 100 * (2 / 3) / 40


def test_neighbour_class_is_not_a_false_positive():
    van = car_row(900, name="Van", dims=SIZES["Car"])  # a small van: the Car detection fits it
    res = evaluate([BASE_GT + [van]], [BASE_DT + [car_row(900, 0.95)]], ["Car"])
    assert_all(res, BASE_R40, keys=("3d_r40", "bev_r40", "bbox_r40"))
    truck = car_row(900, name="Truck", dims=SIZES["Car"])  # not a neighbour: the detection is a false positive
    res = evaluate([BASE_GT + [truck]], [BASE_DT + [car_row(900, 0.95)]], ["Car"])
    assert res["car"]["3d_r40"]["easy"] < BASE_R40 - 0.1
    # a detection named Van is not evaluated at all for Car, and a missed Van is no miss
    res = evaluate([BASE_GT + [van]], [BASE_DT + [car_row(900, 0.95, name="Van")]], ["Car"])
    assert_all(res, BASE_R40, keys=("3d_r40", "bev_r40", "bbox_r40"))
    # Person_sitting for Pedestrian
    def ped(u, s=None, name="Pedestrian"):
        return obj(name, [u, 150.0, u + 30.0, 220.0], loc=(u / 20, 1.6, 12.0), dims=SIZES["Pedestrian"], score=s)

    gt = [[ped(0), ped(300), ped(900, name="Person_sitting")]]
    dt = [[ped(0, 0.9), ped(600, 0.8), ped(300, 0.7), ped(900, 0.95)]]
    res = evaluate(gt, dt, ["Pedestrian"])
    assert_all(res, BASE_R40, keys=("3d_r40", "bev_r40", "bbox_r40"))


def test_detection_on_dontcare_is_ignored_in_2d():
    dontcare = obj("DontCare", [880.0, 140.0, 1000.0, 220.0], loc=(-1000, -1000, -1000), dims=(-1, -1, -1),
                   ry=-10, trunc=-1, occ=-1)
    on_dc = car_row(900, 0.95)  # 2D box inside the DontCare region
    res = evaluate([BASE_GT + [dontcare]], [BASE_DT + [on_dc]], ["Car"])
    assert res["car"]["bbox_r40"] == pytest.approx({k: BASE_R40 for k in LEVELS})
    # the devkit's DontCare test never fires for BEV / 3D boxes: there it is a false positive
    assert res["car"]["3d_r40"]["easy"] < BASE_R40 - 0.1
    # without the DontCare region it is a false positive in 2D as well
    res = evaluate([BASE_GT], [BASE_DT + [on_dc]], ["Car"])
    assert res["car"]["bbox_r40"]["easy"] < BASE_R40 - 0.1


def test_too_hard_ground_truth_and_too_small_detections_are_ignored():
    small = car_row(900, height=20.0)  # below 25 px: ignored at every level
    occluded = car_row(1100, occ=2)    # hard only
    res = evaluate([BASE_GT + [small, occluded]], [BASE_DT], ["Car"])
    assert_all(res, BASE_R40, keys=("3d_r40", "bev_r40", "bbox_r40"))  # a miss changes no precision
    # detected: the small box's detection is ignored (not a false positive); the occluded car's
    # is matched to an ignored object at easy / moderate and a true positive at hard
    res = evaluate([BASE_GT + [small, occluded]], [BASE_DT + [car_row(900, 0.95, height=20.0),
                                                              car_row(1100, 0.85)]], ["Car"])
    assert_all(res, BASE_R40, keys=("3d_r40", "bev_r40", "bbox_r40"), levels=("easy", "moderate"))
    # hard: thresholds 0.9, 0.85, 0.7 with precisions 1, 1, 3/4
    assert_all(res, 100 * (1 + 0.75) / 40, keys=("3d_r40", "bev_r40", "bbox_r40"), levels=("hard",))
    # exactly 40 px is too small for easy (the devkit ignores height <= 40), fine for moderate
    res = evaluate([[car_row(0, height=40.0)]], [[car_row(0, 0.9, height=40.0)]], ["Car"])
    assert res["car"]["3d_r11"]["easy"] == 0.0
    assert res["car"]["3d_r11"]["moderate"] == pytest.approx(100 / 11)
    # a detection exactly 25 px tall counts (the devkit ignores detections below 25 px)
    res = evaluate([[car_row(0, height=30.0)]], [[car_row(0, 0.9, height=25.0)]], ["Car"])
    assert_all(res, 100 / 11, keys=("3d_r11", "bbox_r11"), levels=("moderate",))
    res = evaluate([[car_row(0, height=30.0)]], [[car_row(0, 0.9, height=24.9)]], ["Car"])
    assert_all(res, 0.0, levels=("moderate",))


def test_low_detection_of_another_class_is_an_ignored_candidate():
    """The devkit marks every detection below the minimum height as ignored, whatever its class:
    a high-scored low Car box on a cyclist takes it in the first pass, so the cyclist's own
    lower-scored detection yields no threshold (3D: R40 0 instead of 2.5)."""
    def cyc(u, s=None, name="Cyclist", height=60.0):
        return obj(name, [u, 150.0, u + 30.0, 150.0 + height], loc=(u / 20, 1.6, 12.0), dims=SIZES["Cyclist"],
                   score=s)

    gt = [[cyc(0), cyc(300)]]
    dt = [[cyc(0, 0.9), cyc(300, 0.5)]]
    assert_all(evaluate(gt, dt, ["Cyclist"]), 2.5, keys=("3d_r40", "bev_r40", "bbox_r40"))
    res = evaluate(gt, [dt[0] + [cyc(300, 0.95, name="Car", height=20.0)]], ["Cyclist"])
    assert_all(res, 0.0, keys=("3d_r40", "bev_r40"))
    assert_all(res, 100 / 11, keys=("3d_r11", "bev_r11"))
    assert_all(res, 2.5, keys=("bbox_r40",))  # its 2D box overlaps the cyclist's by only 1/3


def test_vectorised_matches_literal_devkit_loops():
    """Every class / metric / level on noisy simulated frames with tied scores, crowded 2D boxes,
    duplicates, Vans called Cars, DontCare regions: equal to a loop-by-loop transcription."""
    gt = simulate_gt(21, 24, per_frame=(6, 14), max_iou_2d=1.0)
    dt = noisy_predictions(gt, 22, sigma=0.12, dup=0.2, fp_rate=2.0)
    for d in dt:
        d["score"] = np.round(d["score"], 1)  # ties
    res = kitti_eval(gt, dt)
    for cls, min_overlap in (("Car", 0.7), ("Pedestrian", 0.5), ("Cyclist", 0.5)):
        for metric in ("bbox", "bev", "3d"):
            for level in LEVELS:
                r11, r40 = devkit_oracle(gt, dt, cls, metric, level, min_overlap)
                assert res[cls.lower()][f"{metric}_r11"][level] == pytest.approx(r11, abs=1e-9)
                assert res[cls.lower()][f"{metric}_r40"][level] == pytest.approx(r40, abs=1e-9)


def test_ap_decreases_as_jitter_grows():
    gt = simulate_gt(31, 60)
    curves = {}
    for sigma in (0.0, 0.05, 0.1, 0.2, 0.4, 0.8):
        res = kitti_eval(gt, noisy_predictions(gt, 32, sigma=sigma, miss=0.0, fp_rate=0.0, van_as_car=0.0, dup=0.0,
                                             wrong_class=0.0))
        for cls in res:
            for key in ("3d_r40", "bev_r40", "bbox_r40"):
                curves.setdefault((cls, key), []).append(res[cls][key]["moderate"])
    for (cls, key), ap in curves.items():
        assert ap[0] == pytest.approx(100.0), (cls, key)
        assert all(b <= a + 2.0 for a, b in zip(ap, ap[1:])), (cls, key, ap)
        assert ap[-1] < ap[0] - 20, (cls, key, ap)
    assert curves[("car", "3d_r40")][-1] < 5.0


def test_bad_input_is_named():
    gt = [_annotation([car_row(0)])]
    with pytest.raises(ValueError, match="1 ground-truth frames but 2"):
        kitti_eval(gt, [empty_annotation(), empty_annotation()])
    with pytest.raises(ValueError, match="Tram"):
        kitti_eval(gt, [empty_annotation()], classes=["Tram"])
    bad = _annotation([car_row(0, 0.5)])
    bad["score"][0] = np.nan
    with pytest.raises(ValueError, match="frame 0: non-finite score"):
        kitti_eval(gt, [bad])
    del bad["score"]
    with pytest.raises(ValueError, match="lacks score"):
        kitti_eval(gt, [bad])
    # empty frames and classes without any ground truth are fine (AP 0)
    res = kitti_eval([empty_annotation()], [empty_annotation()])
    assert_all(res, 0.0)


def test_evaluate_folder(tmp_path):
    gt = [_annotation(BASE_GT), _annotation([car_row(0)]), _annotation([])]
    dt = [_annotation(BASE_DT), _annotation([car_row(0, 0.5)])]
    write_folder(tmp_path / "label_2", gt, with_score=False)
    write_folder(tmp_path / "pred", dt, with_score=True)  # no file for frame 2: no detections
    res = evaluate_folder(tmp_path / "label_2", tmp_path / "pred")
    assert res == kitti_eval(gt, dt + [empty_annotation()])
    write_folder(tmp_path / "pred0", dt[:1], with_score=True)
    assert evaluate_folder(tmp_path / "label_2", tmp_path / "pred0", frame_ids=[0]) == kitti_eval(gt[:1], dt[:1])
    # the devkit's results/<name>/data/ layout
    write_folder(tmp_path / "sub" / "data", dt, with_score=True)
    assert evaluate_folder(tmp_path / "label_2", tmp_path / "sub") == res
    # a result file for a frame that is not evaluated is an error naming it
    with pytest.raises(ValueError, match="000001.txt"):
        evaluate_folder(tmp_path / "label_2", tmp_path / "pred", frame_ids=["000000", "000002"])
    (tmp_path / "pred" / "000042.txt").write_text("")
    with pytest.raises(ValueError, match="000042.txt"):
        evaluate_folder(tmp_path / "label_2", tmp_path / "pred")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        evaluate_folder(tmp_path / "nowhere", tmp_path / "pred")
    # result files need the score column
    write_folder(tmp_path / "noscore", dt, with_score=False)
    with pytest.raises(ValueError, match="16 columns"):
        evaluate_folder(tmp_path / "label_2", tmp_path / "noscore")


def test_cli_detect_eval_end_to_end(tmp_path, capsys):
    from pointenet.cli.main import main

    gt = simulate_gt(41, 12)
    dt = noisy_predictions(gt, 42, sigma=0.1)
    root = tmp_path / "kitti"
    write_folder(root / "training" / "label_2", gt, with_score=False)
    val = [f"{i:06d}" for i in range(0, 12, 2)]
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "val.txt").write_text("\n".join(val) + "\n")
    pred = tmp_path / "pred"
    write_folder(pred, dt, with_score=True)
    for i in range(1, 12, 2):  # only the val frames' results
        (pred / f"{i:06d}.txt").unlink()
    argv = ["detect", "eval", "--data", f"kitti:{root}", "--predictions", str(pred), "--imageset", "val"]
    assert main(argv + ["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == evaluate_folder(root / "training" / "label_2", pred, val)
    assert set(out) == {"car", "pedestrian", "cyclist"} and list(out["car"]) == list(KEYS)
    assert main(argv) == 0
    table = capsys.readouterr().out
    assert "6 frames" in table and "car" in table and f"{out['car']['3d_r40']['moderate']:.2f}" in table
    # missing folders are named with the expected layout
    assert main(["detect", "eval", "--data", f"kitti:{tmp_path}", "--predictions", str(pred)]) == 2
    assert "training/label_2" in capsys.readouterr().err
    assert main(argv[:-1] + ["test"]) == 2
    assert "ImageSets/test.txt" in capsys.readouterr().err
    assert main(["detect", "eval", "--data", f"modelnet40:{root}", "--predictions", str(pred)]) == 2
    assert "kitti:ROOT" in capsys.readouterr().err


# The official C++ devkit's figures for these sets are fixtures (tests/fixtures/kitti_devkit/, made by
# scripts/kitti_devkit_figures.py; see the README there): every AP of every set is asserted.
DEVKIT_FIXTURES = Path(__file__).resolve().parent / "fixtures" / "kitti_devkit"


def snap_to_boundaries(annos, seed, share=0.35):
    """Copies of ``annos`` with about ``share`` of the boxes put exactly on a difficulty boundary
    (seeded): 2D height exactly 25 or 40 px from an integer top row, truncation exactly 0.15,
    0.30 or 0.50.  DontCare rows are kept as they are."""
    rng = np.random.default_rng(seed)
    out = []
    for ann in annos:
        ann = {k: np.array(v, copy=True) for k, v in ann.items()}
        for i, name in enumerate(ann["name"]):
            snap_h, snap_t = rng.random(2) < share
            height, trunc = rng.choice([25.0, 40.0]), rng.choice([0.15, 0.30, 0.50])
            if name == "DontCare":
                continue
            if snap_h:
                top = float(np.floor(ann["bbox"][i, 1]))
                ann["bbox"][i, 1], ann["bbox"][i, 3] = top, top + height
            if snap_t:
                ann["truncated"][i] = trunc
        out.append(ann)
    return out


def _real_set():
    from pointenet.data.kitti_label import read_label

    label_dir = SHARED_KITTI / "training" / "label_2"
    if not label_dir.is_dir():
        raise FileNotFoundError(f"{label_dir} is absent")
    gt = [read_label(p) for p in sorted(label_dir.glob("*.txt"))]
    return gt, noisy_predictions(gt, 7, sigma=0.05)


def _with_predictions(gt, seed, **kw):
    return gt, noisy_predictions(gt, seed, **kw)


#: name -> () -> (ground truth, detections), one annotation dict per frame (all seeded)
DEVKIT_SETS = {
    "real": _real_set,
    "small": lambda: _with_predictions(simulate_gt(5, 30), 6, sigma=0.1),
    "stress": lambda: _with_predictions(simulate_gt(13, 40, per_frame=(8, 18), max_iou_2d=1.0), 14, sigma=0.1,
                                        dup=0.3, fp_rate=3.0, wrong_class=0.25, round_scores=1),
    "sim": lambda: _with_predictions(simulate_gt(11, 200, max_iou_2d=1.0), 12, sigma=0.15),
    "boundaries": lambda: (lambda gt: (gt, snap_to_boundaries(noisy_predictions(gt, 53, sigma=0.1), 54)))(
        snap_to_boundaries(simulate_gt(51, 200, max_iou_2d=1.0), 52)),
}


def devkit_set(name):
    """Ground truth and detections of the cross-checked set ``name``."""
    return DEVKIT_SETS[name]()


def write_kitti_files(label_dir, result_dir, gt_annos, dt_annos):
    """KITTI label and result files ``000000.txt ...`` (an empty result file for a frame without
    detections, as the devkit needs one per frame)."""
    write_folder(Path(label_dir), gt_annos, with_score=False)
    write_folder(Path(result_dir), dt_annos, with_score=True)


def inputs_sha256(label_dir, result_dir):
    """SHA-256 of the label and result files (names and bytes), to tie a fixture to its inputs."""
    digest = hashlib.sha256()
    for folder in (Path(label_dir), Path(result_dir)):
        for path in sorted(folder.glob("*.txt")):
            digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


@pytest.mark.parametrize("name", list(DEVKIT_SETS))
def test_matches_official_devkit_on_every_figure(name, tmp_path):
    """All 54 APs (3 classes x bbox / bev / 3d x R40 / R11 x 3 levels) of each set equal the
    official C++ devkit's, computed from its 17-digit precision curves."""
    fixture = json.loads((DEVKIT_FIXTURES / f"{name}.json").read_text())
    try:
        gt, dt = devkit_set(name)
    except FileNotFoundError as err:
        pytest.skip(str(err))
    write_kitti_files(tmp_path / "label_2", tmp_path / "pred", gt, dt)
    assert inputs_sha256(tmp_path / "label_2", tmp_path / "pred") == fixture["inputs_sha256"], (
        f"set {name!r}: the generated KITTI files differ from those the devkit evaluated; "
        "regenerate the fixture with scripts/kitti_devkit_figures.py")
    res = evaluate_folder(tmp_path / "label_2", tmp_path / "pred")
    expected = fixture["ap"]
    figures = [(c, k, lv) for c in ("car", "pedestrian", "cyclist") for k in KEYS for lv in LEVELS]
    assert sorted((c, k, lv) for c in expected for k in expected[c] for lv in expected[c][k]) == sorted(figures)
    for cls, key, level in figures:
        assert res[cls][key][level] == pytest.approx(expected[cls][key][level], abs=1e-9), (name, cls, key, level)


def test_no_detections_at_all_gives_zero_ap_not_an_error():
    """Frames with ground truth but no detection of any class: AP 0 everywhere (it crashed)."""
    from pointenet.data.kitti_label import empty_annotation
    from pointenet.metrics.kitti import kitti_eval

    gt = empty_annotation(1)
    gt["name"][0], gt["bbox"][0] = "Car", [100, 100, 200, 200]
    gt["dimensions"][0], gt["location"][0] = [1.5, 1.6, 3.9], [0, 1.5, 20]
    res = kitti_eval([gt, gt], [empty_annotation(0), empty_annotation(0)])
    assert all(v == 0.0 for cls in res.values() for metric in cls.values() for v in metric.values())
