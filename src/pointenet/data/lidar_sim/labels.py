"""KITTI labels of a simulated frame: which objects are labelled, their 2D boxes, truncation and
occlusion, and the ``DontCare`` regions.

Labels cover the objects in the camera's field of view:

* the 2D box is the projection of the 3D box (:func:`pointenet.data.kitti.boxes_to_image_bbox`),
  clipped to the image; ``truncated`` is the fraction of the unclipped projected box outside it;
* ``occluded`` from the fraction ``f`` of the rays reaching the object's shape that were stopped by
  something nearer: 0 (``f < 0.15``), 1 (``f < 0.5``), 2 (otherwise), 3 (unknown: fewer than 10
  rays reach the object);
* an object with fewer than :data:`MIN_POINTS` LiDAR points (or none at all) becomes a
  ``DontCare`` region.
"""

from __future__ import annotations

import numpy as np

from ..kitti import boxes_lidar_to_camera, boxes_to_image_bbox, observation_angle
from ..kitti_label import empty_annotation
from .sensor import IMAGE_SIZE

MIN_POINTS = 5          # fewer LiDAR points than this: DontCare
_MIN_RAYS_KNOWN = 10    # fewer rays reaching an object: occlusion level 3 (unknown)


def object_visibility(owner: np.ndarray, reached: dict, final_owner: np.ndarray, n_obj: int):
    """Points and occlusion level of each object.

    ``owner [N]``: the object index of each kept point (-1: none); ``reached``: per object, the
    flat indices of the rays its shape stops (:meth:`~.raycast.Caster.cast`); ``final_owner``: the
    object index of each ray's nearest hit. Returns ``(counts [n_obj], occlusion [n_obj])`` int64.
    """
    counts = np.bincount(owner[owner >= 0], minlength=n_obj) if n_obj else np.zeros(0, np.int64)
    occlusion = np.full(n_obj, 3, dtype=np.int64)
    for i in range(n_obj):
        if i in reached:
            rays = np.unique(np.concatenate(reached[i]))
            if rays.size >= _MIN_RAYS_KNOWN:
                blocked = 1.0 - np.mean(final_owner[rays] == i)
                occlusion[i] = 0 if blocked < 0.15 else 1 if blocked < 0.5 else 2
    return counts, occlusion


def annotate(objects, boxes, counts, occlusion, calib):
    """Annotation rows for the objects in the camera view, nearest first, ``DontCare`` regions last.

    ``objects``: ``[(cls, ...)]``; ``boxes [M, 7]`` LiDAR boxes; ``counts``, ``occlusion [M]``
    (:func:`object_visibility`). Returns ``(annotation, object index per row or -1)``."""
    if not len(objects):
        return empty_annotation(0), []
    full = boxes_to_image_bbox(boxes, calib, None)
    clipped = boxes_to_image_bbox(boxes, calib, IMAGE_SIZE)
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    area_full, area_clip = _area(full), _area(clipped)
    in_view = (loc[:, 2] > 0) & (area_clip > 0) & (area_full > 0)
    labelled, dontcare = [], []
    for i in np.flatnonzero(in_view)[np.argsort(loc[in_view, 2], kind="stable")]:
        (labelled if counts[i] >= MIN_POINTS else dontcare).append(int(i))
    ann = empty_annotation(len(labelled) + len(dontcare))
    for r, i in enumerate(labelled + dontcare):
        ann["bbox"][r] = clipped[i]
    for r, i in enumerate(labelled):
        ann["name"][r] = objects[i][0]
        ann["truncated"][r] = float(np.clip(1.0 - area_clip[i] / area_full[i], 0.0, 1.0))
        ann["occluded"][r] = occlusion[i]
        ann["alpha"][r] = observation_angle(loc[i:i + 1], ry[i:i + 1])[0]
        ann["dimensions"][r], ann["location"][r], ann["rotation_y"][r] = dims[i], loc[i], ry[i]
    rows = slice(len(labelled), None)
    ann["name"][rows] = "DontCare"
    ann["truncated"][rows], ann["occluded"][rows], ann["alpha"][rows] = -1.0, -1, -10.0
    ann["dimensions"][rows], ann["location"][rows], ann["rotation_y"][rows] = -1.0, -1000.0, -10.0
    return ann, labelled + [-1] * len(dontcare)


def _area(bbox: np.ndarray) -> np.ndarray:
    """Areas of image boxes ``[M, 4]`` (x1, y1, x2, y2)."""
    return (bbox[:, 2] - bbox[:, 0]) * (bbox[:, 3] - bbox[:, 1])
