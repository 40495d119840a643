"""One simulated frame: a street laid out, its primitives ray-cast, the hits turned into points
and the objects into KITTI labels."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..kitti import wrap_angle
from .labels import annotate, object_visibility
from .raycast import Caster
from .sensor import IMAGE_SIZE, Sensor, default_calibration
from .shapes import Primitive, object_parts, place_parts
from .street import distractor_primitive, generate_street, ground_albedo, road_to_lidar


def simulate_frame(seed: int | Sequence[int] = 0, sensor: Sensor | None = None) -> dict:
    """Simulate one KITTI-like frame, a pure function of ``seed`` (an int or a sequence of ints).

    Returns a dict:

    ``points`` float32 ``[N, 4]`` (x, y, z, reflectance) in the LiDAR frame (360 deg scan);
    ``annotation``: the KITTI label dict (:func:`pointenet.data.kitti_label.read_label` format) of
    the objects in the camera view, DontCare regions last; ``calib`` (:func:`default_calibration`);
    ``image_size`` ``(375, 1242)``; ``gt_boxes`` float64 ``[M, 7]`` LiDAR boxes and ``gt_names``
    ``[M]`` of the annotation's non-DontCare rows (same order); ``gt_num_points`` int ``[M]``:
    LiDAR points on each of those objects; ``point_object`` int64 ``[N]``: the row of ``gt_boxes``
    whose object each point was hit on (-1: the ground, a distractor or an unlabelled object);
    ``ground``: the frame's :class:`~.ground.Ground` (``ground.height(x, y)``, LiDAR frame).
    """
    sensor = sensor or Sensor()
    rng = np.random.default_rng(seed)
    objects, distract, road = generate_street(rng, sensor.height)
    ground = road["ground"]
    boxes, prims = _primitives(objects, distract, road, ground, rng)
    caster = Caster(sensor, phase=rng.uniform(0, 2 * math.pi / sensor.num_azimuths), ground=ground)
    reached = caster.cast(prims, rng)
    owner_table = np.array([p.owner for p in prims] + [-1])          # index -1: the ground or nothing
    points, owner = _points(caster, prims, owner_table, road, sensor, rng)
    counts, occlusion = object_visibility(owner, reached, owner_table[caster.prim.ravel()], len(objects))
    calib = default_calibration()
    ann, keep_rows = annotate(objects, boxes, counts, occlusion, calib)
    gt = [i for i in keep_rows if i >= 0]
    row = np.full(len(objects) + 1, -1, dtype=np.int64)               # object index -> gt row (index -1: none)
    row[gt] = np.arange(len(gt))
    return {"points": points, "annotation": ann, "calib": calib, "image_size": IMAGE_SIZE,
            "gt_boxes": boxes[gt].reshape(-1, 7), "gt_names": np.array([objects[i][0] for i in gt], dtype=object),
            "gt_num_points": counts[gt].astype(np.int64), "point_object": row[owner], "ground": ground}


def _primitives(objects, distract, road, ground, rng):
    """LiDAR-frame boxes ``[M, 7]`` of the street's objects, upright on the ground (bottom at the
    ground's height under their centre), and the primitives of the objects (owner: the object's
    index) and distractors (owner -1)."""
    prims: list[Primitive] = []
    boxes = np.zeros((len(objects), 7))
    for i, (cls, (x, y, l, w, h, yaw)) in enumerate(objects):
        lx, ly = road_to_lidar(x, y, road)
        ground_z = float(ground.height(lx, ly))
        box = (lx, ly, ground_z + h / 2, l, w, h, float(wrap_angle(yaw + road["heading"])))
        boxes[i] = box
        prims += place_parts(object_parts(cls, l, w, h, rng), box, ground_z, i)
    prims += [distractor_primitive(geom, albedo, porosity, road, ground) for geom, albedo, porosity in distract]
    return boxes, prims


def _points(caster: Caster, prims: list[Primitive], owner_table: np.ndarray, road, sensor: Sensor, rng):
    """The nearest hits within range, with range noise, reflectance and dropout: ``(points [N, 4]
    float32, owner [N])``, ``owner`` the object index of each point (-1: the ground or a distractor)."""
    t = caster.t.ravel()
    idx = np.flatnonzero(np.isfinite(t) & (t < sensor.max_range))
    prim_of = caster.prim.ravel()[idx]
    rng_t = t[idx] + rng.normal(0, sensor.range_noise, idx.size)
    pts = caster.dirs.reshape(-1, 3)[idx] * rng_t[:, None]
    albedo = np.array([p.albedo for p in prims] + [0.0])[prim_of]      # index -1 -> ground (set below)
    ground = prim_of < 0
    albedo[ground] = ground_albedo(pts[ground], road, rng)
    refl = albedo * (0.3 + 0.7 * caster.cos.ravel()[idx]) + rng.normal(0, sensor.reflectance_noise, idx.size)
    refl = np.clip(refl, 0.0, 1.0)
    p_drop = sensor.dropout + sensor.far_dropout * (rng_t / sensor.max_range) ** 2 * (1 - refl)
    keep = rng.random(idx.size) >= p_drop
    points = np.concatenate([pts[keep], refl[keep, None]], 1).astype(np.float32)
    return points, owner_table[prim_of][keep]
