"""KITTI object detection AP (2D box, bird's-eye view, 3D), with the official devkit's semantics.

This reproduces ``evaluate_object.cpp`` of the KITTI object devkit (and the python port
``kitti_object_eval_python`` used by OpenPCDet / mmdetection3d) rule by rule, so the numbers can be
compared with published ones.  What it computes, per class and difficulty:

**Overlap.**  ``bbox``: 2D IoU of the image boxes.  ``bev``: IoU of the rotated footprints in the
camera ``(x, z)`` plane.  ``3d``: IoU of the 3D boxes (the box spans ``y - h .. y`` along camera
``y``, ``location`` being its bottom centre).  A detection matches a ground-truth box when the
overlap is *strictly greater* than 0.7 (Car) or 0.5 (Pedestrian, Cyclist), for all three metrics.

**What is ignored** (neither a true nor a false positive, nor a missed object):

* ground truth of the *neighbouring class*: Van for Car, Person_sitting for Pedestrian; a
  detection matched to one is not a false positive;
* ground truth too hard for the difficulty (see :data:`~pointenet.data.kitti_label.DIFFICULTIES`):
  occlusion or truncation above the level's maximum, or 2D height ``<=`` the minimum
  (40 / 25 / 25 px; the devkit ignores a box exactly 40 px tall for *easy*);
* detections whose 2D box is *lower* than the level's minimum height -- in **all** metrics, so
  result files must carry the projected 2D box even for 3D evaluation.  The devkit flags such a
  detection as ignored *whatever its class*, so a low detection of another class that overlaps
  an object can still be matched to it (the object is then neither found nor missed, and a
  lower-scored detection of the right class may lose it); reproduced here;
* in the ``bbox`` metric only, detections that overlap a ``DontCare`` region by more than the
  class's minimum overlap, measured as intersection over the *detection's* area.  (The devkit
  runs the same test with the BEV / 3D overlap, but DontCare rows have no 3D box -- location
  -1000 -- so in practice it only ever fires for 2D boxes; the python port says so explicitly.)
* other classes in either file (Truck, Tram, Misc, ...).

**Matching.**  Per frame, ground-truth boxes are visited in file order.  First pass: each takes
the unassigned detection of highest score above the overlap threshold; the scores of the true
positives, over all frames, are sorted and thinned by :func:`get_thresholds` to one score per
1/40 recall step (at most 41).  Second pass, for every such score threshold: only detections
scoring ``>=`` it take part, each ground-truth box takes the candidate of *largest overlap*
among non-ignored detections (an ignored, too-small detection only when no other candidate
exists), and unassigned detections are false positives.  Precision ``tp / (tp + fp)`` at the
i-th threshold is interpolated as the maximum over all later ones, and stored at recall slot
``i / 40``.

**AP.**  ``R40``: mean of the precisions at recall 1/40, 2/40, ..., 40/40 (slot 0 excluded: the
definition of Simonelli et al., ICCV 2019, adopted by the KITTI server in October 2019 and by the
python port's ``get_mAP_R40``).  ``R11``: mean of the 11 slots 0, 4, ..., 40 (recall 0, 0.1,
..., 1; the pre-2019 KITTI / Pascal VOC definition).  Both in percent.

**The fewer-than-41-objects quirk.**  Slot ``i`` receives the i-th chosen threshold, one per true
positive at most, so with ``n <= 40`` valid ground-truth objects even *perfect* detections fill
only slots ``0 .. n-1``: AP_R40 is ``(n - 1) / 40 * 100`` and AP_R11 ``ceil(n / 4) / 11 * 100``
(10 objects: 22.5 and 27.27; 40 objects: 97.5 and 90.91).  Only ``n >= 41`` gives 100.  This is
the devkit's behaviour, kept on purpose; evaluate on enough frames (the KITTI val split has
thousands of objects per class) or read small-set numbers with this in mind.  A class with no
valid ground truth at a difficulty gets AP 0, as in the devkit.

Orientation similarity (AOS) is not computed.

Public API: :func:`kitti_eval` (annotation dicts in, AP dict out), :func:`evaluate_folder`
(label and result folders in), :func:`box_overlaps`, :func:`image_box_overlap`,
:func:`get_thresholds`, :func:`format_table`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..data.kitti_label import DIFFICULTIES, empty_annotation, read_label

__all__ = ["MIN_OVERLAP", "NEIGHBOURS", "METRICS", "N_SAMPLE_PTS", "image_box_overlap", "box_overlaps",
           "get_thresholds", "kitti_eval", "evaluate_folder", "format_table"]

PathLike = str | os.PathLike
#: ``{class: {"3d_r40": {"easy": AP, "moderate": AP, "hard": AP}, ...}}``, AP in percent.
APResult = dict[str, dict[str, dict[str, float]]]

#: Minimum overlap (strictly exceeded) for a match, the same for the bbox, bev and 3d metrics.
#: Car / Pedestrian / Cyclist are the devkit's; Van / Person_sitting / Truck those of the python port.
MIN_OVERLAP = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5, "Van": 0.7, "Person_sitting": 0.5,
               "Truck": 0.7}
#: Neighbouring ground-truth class that is ignored (not a miss, not a false positive) per class.
NEIGHBOURS = {"car": "van", "pedestrian": "person_sitting"}
METRICS = ("bbox", "bev", "3d")
#: Recall slots 0, 1/40, ..., 1.
N_SAMPLE_PTS = 41
_KEY_ORDER = ("3d_r40", "bev_r40", "bbox_r40", "3d_r11", "bev_r11", "bbox_r11")
_NO_DETECTION = -10000000.0  # the devkit's sentinel score: a detection must score above it
_GT_KEYS = ("name", "truncated", "occluded", "bbox", "dimensions", "location", "rotation_y")
_DT_KEYS = ("name", "bbox", "dimensions", "location", "rotation_y", "score")
_MAX_MIN_HEIGHT = max(v[0] for v in DIFFICULTIES.values())
_CHUNK_ELEMS = 1 << 21  # frames are processed in padded chunks of about this many [F, T, D] cells


# ----------------------------------------------------------------------------------- overlaps

def image_box_overlap(boxes: np.ndarray, query: np.ndarray, criterion: int = -1) -> np.ndarray:
    """Pairwise overlap of 2D image boxes, the devkit's ``imageBoxOverlap``.

    Args:
        boxes: ``[N, 4]`` float (left, top, right, bottom), pixels.
        query: ``[K, 4]`` float.
        criterion: ``-1`` intersection over union, ``0`` over the area of ``boxes[n]``,
            ``1`` over the area of ``query[k]``.

    Returns:
        ``[N, K]`` float64; 0 where the boxes do not overlap (no +1 pixel convention).
    """
    a = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(query, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    hit = (iw > 0) & (ih > 0)
    inter = np.where(hit, iw * ih, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    if criterion == -1:
        denom = area_a[:, None] + area_b[None, :] - inter
    elif criterion == 0:
        denom = np.broadcast_to(area_a[:, None], inter.shape)
    elif criterion == 1:
        denom = np.broadcast_to(area_b[None, :], inter.shape)
    else:
        raise ValueError(f"criterion must be -1, 0 or 1, got {criterion}")
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(hit, inter / np.where(hit, denom, 1.0), 0.0)


def _boxes_3d(ann: dict[str, np.ndarray]) -> np.ndarray:
    """``[N, 7]`` (x, z, up, l, w, h, -ry) of KITTI camera-frame boxes, z-up for :mod:`~pointenet.ops.boxes`.

    BEV plane = camera ``(x, z)``; ``up = -y_cam + h/2`` is the centre height (the box spans
    ``y - h .. y``).  The devkit rotates the footprint corners ``(±l/2, ±w/2)`` by
    ``[[cos ry, sin ry], [-sin ry, cos ry]]``, a counter-clockwise rotation by ``-ry`` in the
    ``(x, z)`` plane, hence the yaw ``-ry``.  Columns 0, 1, 3, 4, 6 are the BEV box.
    """
    loc = np.asarray(ann["location"], dtype=np.float64).reshape(-1, 3)
    dim = np.asarray(ann["dimensions"], dtype=np.float64).reshape(-1, 3)  # h, w, l
    ry = np.asarray(ann["rotation_y"], dtype=np.float64).reshape(-1)
    h = dim[:, 0]
    return np.stack([loc[:, 0], loc[:, 2], -loc[:, 1] + h / 2, dim[:, 2], dim[:, 1], h, -ry], axis=1)


def _pair_overlaps(d_box2d: np.ndarray, g_box2d: np.ndarray, d_box3d: np.ndarray, g_box3d: np.ndarray,
                   metric: str) -> np.ndarray:
    """Overlap of row-wise pairs (detection ``k``, ground truth ``k``) -> ``[P]`` float64.

    2D: image IoU.  BEV / 3D: exact rotated IoU (:mod:`pointenet.ops.boxes`, float64), computed
    only for pairs whose bounding circles intersect (the others are 0 exactly) and for boxes
    with non-negative sizes (DontCare rows, sizes -1, overlap nothing, as in the devkit).
    """
    p = len(d_box2d)
    if metric == "bbox":
        a, b = d_box2d, g_box2d
        iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
        ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
        hit = (iw > 0) & (ih > 0)
        inter = np.where(hit, iw * ih, 0.0)
        union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(hit, inter / np.where(hit, union, 1.0), 0.0)
    if metric not in ("bev", "3d"):
        raise ValueError(f"unknown metric {metric!r}; expected one of {', '.join(METRICS)}")
    out = np.zeros(p)
    radius = lambda b: np.hypot(b[:, 3], b[:, 4]) / 2  # noqa: E731
    near = ((d_box3d[:, 3:6] >= 0).all(1) & (g_box3d[:, 3:6] >= 0).all(1)
            & (np.hypot(d_box3d[:, 0] - g_box3d[:, 0], d_box3d[:, 1] - g_box3d[:, 1])
               < radius(d_box3d) + radius(g_box3d) + 1e-6))
    k = np.flatnonzero(near)
    if len(k) == 0:
        return out
    import torch

    from ..ops import boxes as box_ops

    a = torch.from_numpy(np.ascontiguousarray(d_box3d[k]))
    b = torch.from_numpy(np.ascontiguousarray(g_box3d[k]))
    aligned = box_ops.bev_iou_aligned if metric == "bev" else box_ops.iou_3d_aligned
    out[k] = aligned(a, b).detach().cpu().numpy()
    return out


def box_overlaps(gt: dict[str, np.ndarray], dt: dict[str, np.ndarray], metric: str) -> np.ndarray:
    """Overlap of every detection with every ground-truth object of one frame.

    Args:
        gt, dt: annotation dicts (see :mod:`pointenet.data.kitti_label`), ``G`` and ``D`` rows.
        metric: ``"bbox"`` (2D IoU), ``"bev"`` (rotated IoU in the camera x-z plane) or
            ``"3d"`` (3D IoU; the box spans ``y - h .. y``).

    Returns:
        ``[D, G]`` float64 numpy array (detections are rows, as in the devkit); rows without a
        3D box (DontCare, sizes -1) have BEV / 3D overlap 0.
    """
    d, g = len(dt["name"]), len(gt["name"])
    jj, ii = np.meshgrid(np.arange(d), np.arange(g), indexing="ij")
    jj, ii = jj.ravel(), ii.ravel()
    d2 = np.asarray(dt["bbox"], dtype=np.float64).reshape(-1, 4)
    g2 = np.asarray(gt["bbox"], dtype=np.float64).reshape(-1, 4)
    d3, g3 = _boxes_3d(dt), _boxes_3d(gt)
    return _pair_overlaps(d2[jj], g2[ii], d3[jj], g3[ii], metric).reshape(d, g)


# --------------------------------------------------------------------------------- thresholds

def get_thresholds(scores: Sequence[float], num_gt: int, num_sample_pts: int = N_SAMPLE_PTS) -> np.ndarray:
    """Score thresholds at (about) evenly spaced recall steps, the devkit's ``getThresholds``.

    ``scores`` are the scores of the first-pass true positives, ``num_gt`` the number of valid
    ground-truth objects.  Walking the scores from the highest, score ``i`` (recall ``(i+1)/n``)
    is kept when the next recall step ``k/(num_sample_pts-1)`` is at least as close to its
    recall as to the following one's; the lowest score is always kept.  Float operations are
    done in the devkit's order, so the chosen thresholds are bit-identical.

    Returns:
        float64 array of at most ``num_sample_pts`` thresholds, descending.
    """
    if num_gt < 1:
        raise ValueError(f"num_gt must be >= 1, got {num_gt}")
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())[::-1]
    n = len(s)
    if n == 0:
        return s.copy()
    left = np.arange(1, n + 1, dtype=np.int64) / num_gt  # recall with score i kept, (i+1)/n
    right = np.empty_like(left)  # recall with score i+1 kept, (i+2)/n; the last uses its own
    right[:-1], right[-1] = left[1:], left[-1]
    step = 1 / (num_sample_pts - 1.0)
    out: list[float] = []
    current, start = 0.0, 0
    while start < n and len(out) < num_sample_pts:
        keep = ~((right[start:] - current) < (current - left[start:]))
        keep[-1] = True
        i = start + int(np.argmax(keep))
        out.append(s[i])
        current += step
        start = i + 1
    return np.asarray(out, dtype=np.float64)


# ----------------------------------------------------------------------------------- matching

class _Frame:
    """One frame's arrays, restricted to the evaluated classes (and their neighbours)."""

    def __init__(self, index: int, gt: dict[str, np.ndarray], dt: dict[str, np.ndarray],
                 classes: Sequence[str]):
        _check(gt, _GT_KEYS, f"ground truth of frame {index}")
        _check(dt, _DT_KEYS, f"detections of frame {index}")
        gname = np.array([str(n).lower() for n in gt["name"]], dtype=object)
        dname = np.array([str(n).lower() for n in dt["name"]], dtype=object)
        wanted = set(classes) | {NEIGHBOURS[c] for c in classes if c in NEIGHBOURS}
        gi = np.flatnonzero([n in wanted for n in gname])
        dbox_all = np.asarray(dt["bbox"], dtype=np.float64).reshape(-1, 4)
        # the devkit flags *every* detection lower than the level's minimum height as ignored
        # (not only those of the evaluated class): it may still be matched to an object
        small = np.abs(dbox_all[:, 3] - dbox_all[:, 1]) < _MAX_MIN_HEIGHT
        di = np.flatnonzero([n in classes or sm for n, sm in zip(dname, small)])
        if not np.all(np.isfinite(np.asarray(dt["score"], dtype=np.float64))):
            raise ValueError(f"detections of frame {index}: non-finite score")
        gsub = {k: np.asarray(gt[k])[gi] for k in _GT_KEYS}
        dsub = {k: np.asarray(dt[k])[di] for k in _DT_KEYS}
        for what, ann in (("ground truth", gsub), ("detections", dsub)):
            for k in ("bbox", "dimensions", "location", "rotation_y"):
                if not np.all(np.isfinite(np.asarray(ann[k], dtype=np.float64))):
                    raise ValueError(f"{what} of frame {index}: non-finite {k}")
        self.gname, self.dname = gname[gi], dname[di]
        gbox = np.asarray(gsub["bbox"], dtype=np.float64).reshape(-1, 4)
        dbox = np.asarray(dsub["bbox"], dtype=np.float64).reshape(-1, 4)
        self.g_height = gbox[:, 3] - gbox[:, 1]
        self.g_occ = np.asarray(gsub["occluded"], dtype=np.float64)
        self.g_trunc = np.asarray(gsub["truncated"], dtype=np.float64)
        self.d_height = np.abs(dbox[:, 3] - dbox[:, 1])
        self.d_score = np.asarray(dsub["score"], dtype=np.float64)
        self.g_box2d, self.d_box2d = gbox, dbox
        self.g_box3d, self.d_box3d = _boxes_3d(gsub), _boxes_3d(dsub)
        self.overlaps: dict[str, np.ndarray] = {}  # metric -> [D, G], filled by _fill_overlaps
        dc = np.asarray(gt["bbox"], dtype=np.float64).reshape(-1, 4)[gname == "dontcare"]
        # largest share of each detection's 2D box covered by one DontCare region
        self.dc_cover = (image_box_overlap(dbox, dc, 0).max(axis=1) if len(dc)
                         else np.zeros(len(dbox)))


def _fill_overlaps(frames: list[_Frame]) -> None:
    """Every frame's ``[D, G]`` overlaps, computed at once for the pairs that can ever match.

    A detection of class ``c`` can only be matched to ground truth of ``c`` or its neighbour, a
    detection of any class lower than 40 px to any object (as an ignored detection); other pairs
    keep overlap 0 (they are never looked at).
    """
    pairs, d2, g2, d3, g3 = [], [np.zeros((0, 4))], [np.zeros((0, 4))], [np.zeros((0, 7))], [np.zeros((0, 7))]
    for fr in frames:
        partner = np.array([NEIGHBOURS.get(n, "") for n in fr.dname], dtype=object)
        ok = ((fr.dname[:, None] == fr.gname[None, :]) | (partner[:, None] == fr.gname[None, :])
              | (fr.d_height < _MAX_MIN_HEIGHT)[:, None])
        jj, ii = np.nonzero(ok.reshape(len(fr.dname), len(fr.gname)))
        pairs.append((jj, ii))
        d2.append(fr.d_box2d[jj])
        g2.append(fr.g_box2d[ii])
        d3.append(fr.d_box3d[jj])
        g3.append(fr.g_box3d[ii])
    d2, g2, d3, g3 = (np.concatenate(x) for x in (d2, g2, d3, g3))
    cuts = np.cumsum([len(jj) for jj, _ in pairs])[:-1]
    for m in METRICS:
        for fr, (jj, ii), ov in zip(frames, pairs, np.split(_pair_overlaps(d2, g2, d3, g3, m), cuts)):
            dense = np.zeros((len(fr.dname), len(fr.gname)))
            dense[jj, ii] = ov
            fr.overlaps[m] = dense


def _check(ann, keys, what) -> None:
    if not isinstance(ann, dict):
        raise ValueError(f"{what}: expected an annotation dict, got {type(ann).__name__}")
    missing = [k for k in keys if k not in ann]
    if missing:
        raise ValueError(f"{what}: annotation lacks {', '.join(missing)}")
    n = len(ann["name"])
    for k in keys:
        if len(ann[k]) != n:
            raise ValueError(f"{what}: {k!r} has {len(ann[k])} rows, 'name' has {n}")


class _Chunk:
    """Frames padded to common sizes: detections ``[F, D]``, ground truth ``[F, G]``."""

    def __init__(self, frames: list[_Frame], gsel: list[np.ndarray], gcls: list[np.ndarray],
                 dsel: list[np.ndarray], dcls: list[np.ndarray]):
        f = len(frames)
        self.D = d = max((len(s) for s in dsel), default=0)
        self.G = g = max((len(s) for s in gsel), default=0)
        self.d_valid = np.zeros((f, d), bool)
        self.d_class = np.zeros((f, d), bool)  # named as the evaluated class
        self.score = np.full((f, d), -np.inf)
        self.d_height = np.zeros((f, d))
        self.dc_cover = np.zeros((f, d))
        self.g_valid = np.zeros((f, g), bool)
        self.g_class = np.zeros((f, g), np.int64)  # 1: the class, 0: its neighbour
        self.g_height = np.zeros((f, g))
        self.g_occ = np.zeros((f, g))
        self.g_trunc = np.zeros((f, g))
        self.overlaps = {m: np.zeros((f, d, g)) for m in METRICS}
        for r, (fr, gs, gc, ds, dc) in enumerate(zip(frames, gsel, gcls, dsel, dcls)):
            nd, ng = len(ds), len(gs)
            self.d_valid[r, :nd] = True
            self.d_class[r, :nd] = dc
            self.score[r, :nd] = fr.d_score[ds]
            self.d_height[r, :nd] = fr.d_height[ds]
            self.dc_cover[r, :nd] = fr.dc_cover[ds]
            self.g_valid[r, :ng] = True
            self.g_class[r, :ng] = gc
            self.g_height[r, :ng] = fr.g_height[gs]
            self.g_occ[r, :ng] = fr.g_occ[gs]
            self.g_trunc[r, :ng] = fr.g_trunc[gs]
            for m in METRICS:
                self.overlaps[m][r, :nd, :ng] = fr.overlaps[m][np.ix_(ds, gs)]


def _chunks(frames: list[_Frame], cls: str) -> list[_Chunk]:
    """The frames' detections and ground truth of ``cls`` (and its neighbour), in padded chunks."""
    neighbour = NEIGHBOURS.get(cls)
    gsel, gcls, dsel, dcls = [], [], [], []
    for fr in frames:
        is_cls = fr.gname == cls
        is_nb = (fr.gname == neighbour) if neighbour else np.zeros(len(fr.gname), bool)
        gs = np.flatnonzero(is_cls | is_nb)  # file order kept: the greedy matching depends on it
        gsel.append(gs)
        gcls.append(is_cls[gs].astype(np.int64))
        is_cls = fr.dname == cls
        ds = np.flatnonzero(is_cls | (fr.d_height < _MAX_MIN_HEIGHT))
        dsel.append(ds)
        dcls.append(is_cls[ds])
    order = sorted(range(len(frames)), key=lambda i: len(dsel[i]))
    out, start = [], 0
    while start < len(order):
        stop, d_max = start, 1
        while stop < len(order):
            d_new = max(d_max, len(dsel[order[stop]]))
            if stop > start and (stop - start + 1) * d_new * N_SAMPLE_PTS > _CHUNK_ELEMS:
                break
            d_max, stop = d_new, stop + 1
        idx = order[start:stop]
        out.append(_Chunk([frames[i] for i in idx], [gsel[i] for i in idx], [gcls[i] for i in idx],
                          [dsel[i] for i in idx], [dcls[i] for i in idx]))
        start = stop
    return out


def _ignore_flags(ch: _Chunk, difficulty: str):
    """Devkit ``cleanData``: ``ignored_gt`` 0 (valid) / 1 (ignored); ``ignored_det`` 1 for any
    detection lower than the minimum height, else 0 for the class and -1 (not evaluated)."""
    min_h, max_occ, max_trunc = DIFFICULTIES[difficulty]
    too_hard = (ch.g_occ > max_occ) | (ch.g_trunc > max_trunc) | (ch.g_height <= min_h)
    ig_gt = np.where((ch.g_class == 1) & ~too_hard, 0, 1)
    ig_det = np.where(ch.d_height < min_h, 1, np.where(ch.d_class, 0, -1))
    return ig_gt, ig_det


def _first_pass(ch: _Chunk, cand: np.ndarray, ig_gt: np.ndarray, ig_det: np.ndarray) -> np.ndarray:
    """Scores of the true positives when each object takes its highest-scoring candidate."""
    if ch.D == 0:  # no detection in any frame of the chunk
        return np.zeros(0)
    f = cand.shape[0]
    rows = np.arange(f)
    assigned = np.zeros((f, ch.D), bool)
    live = (ch.score > _NO_DETECTION) & (ig_det != -1)
    found_scores = []
    for g in range(ch.G):
        c = cand[:, :, g] & ~assigned & live
        j = np.where(c, ch.score, -np.inf).argmax(axis=1)
        found = c[rows, j]
        tp = found & (ig_gt[:, g] == 0) & (ig_det[rows, j] == 0)
        found_scores.append(ch.score[rows[tp], j[tp]])
        assigned[rows[found], j[found]] = True
    return np.concatenate(found_scores) if found_scores else np.zeros(0)


def _second_pass(ch: _Chunk, cand: np.ndarray, overlaps: np.ndarray, ig_gt: np.ndarray,
                 ig_det: np.ndarray, dc_hit: np.ndarray | None, thresholds: np.ndarray):
    """``tp, fp, fn`` (each ``[T]``) with only detections scoring >= each threshold taking part."""
    t = len(thresholds)
    tp, fp, fn = np.zeros(t, np.int64), np.zeros(t, np.int64), np.zeros(t, np.int64)
    valid_gt = ch.g_valid & (ig_gt == 0)
    if ch.D == 0:
        fn += int(valid_gt.sum())
        return tp, fp, fn
    active = (ch.d_valid & (ig_det != -1))[:, None, :] & (ch.score[:, None, :] >= thresholds[None, :, None])
    assigned = np.zeros_like(active)
    det0 = (ig_det == 0)[:, None, :]
    det1 = (ig_det == 1)[:, None, :]
    for g in range(ch.G):
        fi = np.flatnonzero(ch.g_valid[:, g])
        if len(fi) == 0:
            continue
        c = cand[fi, None, :, g] & active[fi] & ~assigned[fi]  # [f, T, D]
        c0 = c & det0[fi]
        any0 = c0.any(axis=-1)
        j0 = np.where(c0, overlaps[fi, None, :, g], -1.0).argmax(axis=-1)  # first largest overlap
        c1 = c & det1[fi]
        any1 = c1.any(axis=-1)
        j1 = c1.argmax(axis=-1)  # first ignored candidate, used only when no valid one exists
        found = any0 | any1
        valid = (ig_gt[fi, g] == 0)[:, None]
        fn += (~found & valid).sum(axis=0)
        tp += (any0 & valid).sum(axis=0)
        r, k = np.nonzero(found)
        assigned[fi[r], k, np.where(any0, j0, j1)[r, k]] = True
    left = active & ~assigned & det0
    if dc_hit is not None:
        left &= ~dc_hit[:, None, :]
    fp += left.sum(axis=(0, 2))
    return tp, fp, fn


def _average_precision(tp: np.ndarray, fp: np.ndarray) -> dict[str, float]:
    """AP R11 and R40 (percent) from the counts at each threshold.  A threshold with neither a
    true nor a false positive (possible only in contrived cases) gets precision 0, where the
    devkit would divide 0 by 0."""
    prec = np.zeros(N_SAMPLE_PTS)
    n = min(len(tp), N_SAMPLE_PTS)
    denom = (tp + fp)[:n]
    prec[:n] = np.where(denom > 0, tp[:n] / np.maximum(denom, 1), 0.0)
    prec = np.maximum.accumulate(prec[::-1])[::-1]  # max over this and all higher recalls
    r11 = 0.0
    for v in prec[0::4].tolist():  # summed in the devkit's order
        r11 += v
    r40 = 0.0
    for v in prec[1:].tolist():
        r40 += v
    return {"r11": r11 / 11 * 100, "r40": r40 / 40 * 100}


def _canonical_class(name: str) -> str:
    for c in MIN_OVERLAP:
        if c.lower() == str(name).lower():
            return c.lower()
    raise ValueError(f"cannot evaluate class {name!r}; supported: {', '.join(MIN_OVERLAP)}")


def kitti_eval(gt_annos: Sequence[dict[str, np.ndarray]], dt_annos: Sequence[dict[str, np.ndarray]],
               classes: Iterable[str] = ("Car", "Pedestrian", "Cyclist")) -> APResult:
    """KITTI AP of detections against ground truth, frame by frame (devkit semantics, see module doc).

    Args:
        gt_annos: one annotation dict per frame (:func:`~pointenet.data.kitti_label.read_label`
            of a ``label_2`` file): ``name``, ``truncated``, ``occluded``, ``bbox [N, 4]``,
            ``dimensions [N, 3]`` (h, w, l), ``location [N, 3]``, ``rotation_y``.
        dt_annos: as many annotation dicts of detections, with ``score``; names compared
            case-insensitively, ``alpha`` unused.
        classes: which classes to evaluate (Car, Pedestrian, Cyclist; also Van,
            Person_sitting, Truck as in the python port, without neighbours).

    Returns:
        ``{"car": {"3d_r40": {"easy": E, "moderate": M, "hard": H}, "bev_r40": ..., "bbox_r40": ...,
        "3d_r11": ..., "bev_r11": ..., "bbox_r11": ...}, "pedestrian": ..., ...}``, AP in percent
        (Python floats).
    """
    gt_annos, dt_annos = list(gt_annos), list(dt_annos)
    if len(gt_annos) != len(dt_annos):
        raise ValueError(f"{len(gt_annos)} ground-truth frames but {len(dt_annos)} detection frames")
    names = []
    for c in classes:
        c = _canonical_class(c)
        if c not in names:
            names.append(c)
    if not names:
        raise ValueError("no class to evaluate")
    frames = [_Frame(i, gt, dt, names) for i, (gt, dt) in enumerate(zip(gt_annos, dt_annos))]
    _fill_overlaps(frames)
    result: APResult = {}
    for cls in names:
        min_ov = next(v for k, v in MIN_OVERLAP.items() if k.lower() == cls)
        chunks = _chunks(frames, cls)
        per: dict[str, dict[str, float]] = {k: {} for k in _KEY_ORDER}
        for metric in METRICS:
            cands = [ch.overlaps[metric] > min_ov for ch in chunks]
            for ch, c in zip(chunks, cands):
                c &= ch.d_valid[:, :, None] & ch.g_valid[:, None, :]
            for diff in DIFFICULTIES:
                flags = [_ignore_flags(ch, diff) for ch in chunks]
                num_gt = int(sum((ch.g_valid & (ig == 0)).sum() for ch, (ig, _) in zip(chunks, flags)))
                scores = np.concatenate([np.zeros(0)] + [_first_pass(ch, c, ig, idet) for ch, c, (ig, idet)
                                                         in zip(chunks, cands, flags)])
                thresholds = get_thresholds(scores, num_gt) if num_gt > 0 else np.zeros(0)
                t = len(thresholds)
                tp, fp = np.zeros(t, np.int64), np.zeros(t, np.int64)
                if t:
                    for ch, c, (ig, idet) in zip(chunks, cands, flags):
                        dc_hit = ch.dc_cover > min_ov if metric == "bbox" else None
                        a, b, _ = _second_pass(ch, c, ch.overlaps[metric], ig, idet, dc_hit, thresholds)
                        tp += a
                        fp += b
                ap = _average_precision(tp, fp)
                per[f"{metric}_r40"][diff] = float(ap["r40"])
                per[f"{metric}_r11"][diff] = float(ap["r11"])
        result[cls] = per
    return result


# -------------------------------------------------------------------------------------- files

def _frame_id(f) -> str:
    if isinstance(f, (int, np.integer)):
        return f"{int(f):06d}"
    s = str(f).strip()
    if s.endswith(".txt"):
        s = s[:-4]
    if not s:
        raise ValueError("empty frame id")
    return s


def evaluate_folder(label_dir: PathLike, result_dir: PathLike, frame_ids: Iterable | None = None,
                    classes: Iterable[str] = ("Car", "Pedestrian", "Cyclist")) -> APResult:
    """KITTI AP of a folder of result files against a folder of label files.

    Args:
        label_dir: ``label_2``-style folder, one ``<frame>.txt`` (15 columns) per frame.
        result_dir: one ``<frame>.txt`` (16 columns: label + score) per frame; a missing file
            means no detections in that frame.  The devkit's ``result_dir/data/`` layout is
            accepted too.
        frame_ids: frames to evaluate (``"000123"`` or ``123``); default all label files.
        classes: as for :func:`kitti_eval`.

    Returns:
        The dict of :func:`kitti_eval`.

    Raises:
        FileNotFoundError: a folder is missing.
        KittiLabelError: a label or result file is malformed or a listed label file is absent.
        ValueError: no frames, or result files for frames that are not evaluated (named).
    """
    label_dir, result_dir = Path(label_dir), Path(result_dir)
    if not label_dir.is_dir():
        raise FileNotFoundError(f"{label_dir}: no such ground-truth label folder")
    if not result_dir.is_dir():
        raise FileNotFoundError(f"{result_dir}: no such result folder")
    if not any(result_dir.glob("*.txt")) and (result_dir / "data").is_dir():
        result_dir = result_dir / "data"  # the devkit's results/<name>/data/ layout
    if frame_ids is None:
        ids = sorted(p.stem for p in label_dir.glob("*.txt"))
        if not ids:
            raise ValueError(f"{label_dir}: no label files (<frame>.txt)")
    else:
        ids = [_frame_id(f) for f in frame_ids]
        if not ids:
            raise ValueError("no frames to evaluate")
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"frame ids listed twice: {', '.join(dup[:5])}")
    results = {p.stem: p for p in result_dir.glob("*.txt")}
    unknown = sorted(set(results) - set(ids))
    if unknown:
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        raise ValueError(f"{result_dir}: result files for frames that are not evaluated: "
                         f"{', '.join(u + '.txt' for u in unknown[:5])}{more}")
    gt = [read_label(label_dir / f"{i}.txt", with_score=False) for i in ids]
    dt = [read_label(results[i], with_score=True) if i in results else empty_annotation(0) for i in ids]
    return kitti_eval(gt, dt, classes)


def format_table(result: APResult) -> str:
    """A readable table of a :func:`kitti_eval` result: one line per class and metric."""
    lines = [f"{'class':<15}{'metric':<10}{'easy':>9}{'moderate':>10}{'hard':>9}"]
    for cls, per in result.items():
        for key in _KEY_ORDER:
            if key in per:
                v = per[key]
                lines.append(f"{cls:<15}{key:<10}{v['easy']:>9.2f}{v['moderate']:>10.2f}{v['hard']:>9.2f}")
    return "\n".join(lines)
