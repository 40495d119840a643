"""KITTI object labels and detection results: one text format, read and written here.

A label file has one object per line, 15 whitespace-separated columns, plus a 16th (``score``)
in detection result files::

    type truncated occluded alpha  left top right bottom  height width length  x y z  rotation_y [score]

``type`` is one of Car, Van, Truck, Pedestrian, Person_sitting, Cyclist, Tram, Misc, DontCare;
the box is in the **rectified camera frame** (x right, y down, z forward), ``(x, y, z)`` is the
centre of the box's *bottom* face, ``rotation_y`` the yaw about the camera y axis in
``[-pi, pi]``; the 2D box is in image pixels.

An annotation is a dict of numpy arrays, one row per object, in file order:

===============  ==========  ======================================
key              shape       meaning
===============  ==========  ======================================
``name``         ``[N]``     object type (str)
``truncated``    ``[N]``     float in [0, 1]
``occluded``     ``[N]``     int 0 (visible) .. 3 (unknown), -1 DontCare
``alpha``        ``[N]``     observation angle
``bbox``         ``[N, 4]``  left, top, right, bottom (pixels)
``dimensions``   ``[N, 3]``  height, width, length (metres), file order
``location``     ``[N, 3]``  bottom centre, camera frame (metres)
``rotation_y``   ``[N]``     yaw about camera y
``score``        ``[N]``     detection score (0 for ground truth)
===============  ==========  ======================================
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

__all__ = ["KittiLabelError", "CLASSES", "DIFFICULTIES", "empty_annotation", "read_label",
           "write_label", "difficulty"]

PathLike = str | os.PathLike

CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc",
           "DontCare")
# Official KITTI difficulty levels: 2D box height (px) that must be exceeded, maximum occlusion level,
# maximum truncation.  A level includes every object that meets its thresholds (hard ⊇ moderate ⊇ easy).
DIFFICULTIES = {"easy": (40.0, 0, 0.15), "moderate": (25.0, 1, 0.30), "hard": (25.0, 2, 0.50)}

_FLOAT_KEYS = ("truncated", "alpha", "rotation_y", "score")


class KittiLabelError(ValueError):
    """A KITTI label / result file is missing or malformed; the message starts with its path."""


def read_ascii(path: Path, what: str, error: type = KittiLabelError, missing: str = "") -> str:
    """The text of a KITTI ascii file; ``error(f"{path}: ...")`` when it is missing (``missing`` is
    appended to that message, e.g. the expected layout) or not ascii text."""
    try:
        return path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise error(f"{path}: no such {what}{missing}") from None
    except (UnicodeDecodeError, OSError) as err:
        raise error(f"{path}: not a KITTI {what} text file ({err})") from None


def empty_annotation(n: int = 0) -> dict[str, np.ndarray]:
    """An annotation with ``n`` zero rows (``name`` empty strings)."""
    return {"name": np.full(n, "", dtype=object), "truncated": np.zeros(n), "occluded": np.zeros(n, np.int64),
            "alpha": np.zeros(n), "bbox": np.zeros((n, 4)), "dimensions": np.zeros((n, 3)),
            "location": np.zeros((n, 3)), "rotation_y": np.zeros(n), "score": np.zeros(n)}


def read_label(path: PathLike, with_score: bool | None = None) -> dict[str, np.ndarray]:
    """Read a label (15 columns) or result (16 columns) file into an annotation dict.

    ``with_score=None`` accepts both; ``True`` requires the score column, ``False`` forbids it.
    Blank lines are skipped.  Raises :class:`KittiLabelError` naming the file and line.
    """
    path = Path(path)
    text = read_ascii(path, "label file")
    rows = [(i, line.split()) for i, line in enumerate(text.splitlines(), 1) if line.strip()]
    ann = empty_annotation(len(rows))
    for r, (lineno, cols) in enumerate(rows):
        where = f"{path}:{lineno}"
        if len(cols) not in (15, 16) or (with_score is True and len(cols) != 16) or \
                (with_score is False and len(cols) != 15):
            want = {True: "16 columns (15 + score)", False: "15 columns"}.get(with_score, "15 or 16 columns")
            raise KittiLabelError(f"{where}: expected {want}, got {len(cols)}")
        if cols[0] not in CLASSES:
            raise KittiLabelError(f"{where}: unknown object type {cols[0]!r}; expected one of {', '.join(CLASSES)}")
        try:
            vals = [float(c) for c in cols[1:]]
        except ValueError:
            raise KittiLabelError(f"{where}: non-numeric value in {' '.join(cols[1:])!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise KittiLabelError(f"{where}: non-finite value")
        if vals[1] != int(vals[1]) or not -1 <= vals[1] <= 3:
            raise KittiLabelError(f"{where}: occlusion must be -1 (DontCare), 0, 1, 2 or 3, got {cols[2]}")
        ann["name"][r] = cols[0]
        ann["truncated"][r], ann["occluded"][r], ann["alpha"][r] = vals[0], int(vals[1]), vals[2]
        ann["bbox"][r], ann["dimensions"][r], ann["location"][r] = vals[3:7], vals[7:10], vals[10:13]
        ann["rotation_y"][r] = vals[13]
        ann["score"][r] = vals[14] if len(vals) == 15 else 0.0
    return ann


def write_label(path: PathLike, ann: dict[str, np.ndarray], with_score: bool = True) -> None:
    """Write an annotation dict as a KITTI label (``with_score=False``) or result file.

    Written to a temporary file and renamed, so a reader never sees half a file.
    """
    path = Path(path)
    n = len(ann["name"])
    lines = []
    for i in range(n):
        vals = [ann["truncated"][i], int(ann["occluded"][i]), ann["alpha"][i], *ann["bbox"][i],
                *ann["dimensions"][i], *ann["location"][i], ann["rotation_y"][i]]
        if with_score:
            vals.append(ann["score"][i])
        text = " ".join(f"{v:d}" if isinstance(v, int) else f"{float(v):.4f}" for v in vals)
        lines.append(f"{ann['name'][i]} {text}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in lines), encoding="ascii")
    os.replace(tmp, path)


def difficulty(ann: dict[str, np.ndarray]) -> np.ndarray:
    """Hardest-first difficulty of each object: 0 easy, 1 moderate, 2 hard, -1 none of them.

    An object is *easy* when its 2D box is taller than 40 px, it is fully visible (occlusion 0)
    and truncated <= 0.15; *moderate*: taller than 25 px, occlusion <= 1, truncation <= 0.30;
    *hard*: taller than 25 px, occlusion <= 2, truncation <= 0.50.  (The devkit ignores a box
    exactly 40 / 25 px tall, so the height test is strict, as there.)  The value returned is the easiest level the object meets; DontCare regions get -1.
    """
    height = ann["bbox"][:, 3] - ann["bbox"][:, 1]
    out = np.full(len(height), -1, dtype=np.int64)
    for level, (min_h, max_occ, max_trunc) in reversed(list(enumerate(DIFFICULTIES.values()))):
        ok = (height > min_h) & (ann["occluded"] <= max_occ) & (ann["truncated"] <= max_trunc)
        out[ok] = level
    out[ann["name"] == "DontCare"] = -1
    return out
