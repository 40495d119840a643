"""KITTI 3D object detection data: LiDAR scans, calibration, image sizes, boxes, result files.

On-disk layout (``ROOT`` is what ``--data kitti:ROOT`` names)::

    ROOT/ImageSets/{train,val,trainval,test}.txt   optional: one frame id per line
    ROOT/training/velodyne/000000.bin              float32 x, y, z, reflectance (LiDAR frame)
    ROOT/training/velodyne_reduced/000000.bin      optional: the same scan cropped to the camera view
    ROOT/training/calib/000000.txt                 P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
    ROOT/training/image_2/000000.png               left colour image (only its size is read)
    ROOT/training/label_2/000000.txt               labels (see :mod:`pointenet.data.kitti_label`)
    ROOT/testing/...                               the same without label_2

Coordinate frames:

* **LiDAR** (Velodyne): x forward, y left, z up, metres, origin at the sensor (about 1.73 m above
  the road, so the ground is near ``z = -1.73``).
* **Rectified camera** (``rect``): x right, y down, z forward (the frame of the labels).
  ``p_rect = R0_rect @ (Tr_velo_to_cam @ [p_lidar, 1])``.
* **Image**: pixels ``(u, v)``, ``[u*d, v*d, d] = P2 @ [p_rect, 1]`` (``d`` is the depth).

Box conventions (both are converted with :func:`boxes_camera_to_lidar` /
:func:`boxes_lidar_to_camera`):

* **Camera (KITTI label)**: ``location [N, 3]`` is the centre of the box's *bottom* face in the
  rect frame, ``dimensions [N, 3]`` are ``(h, w, l)``, ``rotation_y [N]`` is the yaw about the
  camera's y axis (pointing down), 0 when the object faces the camera's +x, in ``[-pi, pi]``.
* **LiDAR (OpenPCDet)**: ``boxes [N, 7] = (x, y, z, l, w, h, yaw)`` with ``(x, y, z)`` the box's
  geometric *centre* in the LiDAR frame, ``l`` along the heading, ``yaw`` about +z measured from
  +x, wrapped to ``[-pi, pi)``.

  Camera -> LiDAR: the centre is the bottom centre lifted by ``h / 2`` (``y_rect - h / 2``, the
  camera y axis points down) mapped with :meth:`Calibration.rect_to_lidar`;
  ``yaw = -rotation_y - pi / 2``.  LiDAR -> camera is the exact inverse.  As in OpenPCDet and the
  KITTI devkit, the small rotation between the camera's y axis and the LiDAR's z axis (a fraction
  of a degree) is neglected for the heading and the vertical lift; the conversions still invert
  each other exactly.

Result files (:func:`write_detections`) follow the KITTI devkit submission convention: one line
per detection, ``truncated = -1`` and ``occluded = -1`` (unknown for a detector), ``alpha`` the
observation angle ``rotation_y - arctan2(x, z)`` of the box centre, the 2D box the bounding
rectangle of the projected 3D box clipped to the image, and a 16th ``score`` column.

Every problem with a file raises :class:`KittiDataError` (a ``ValueError``) whose message starts
with the file or folder path.  Arrays use numpy; geometry is computed in float64.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Sequence

import numpy as np

from .kitti_label import CLASSES, empty_annotation, read_ascii, read_label, write_label

__all__ = ["KittiDataError", "read_velodyne", "png_size", "Calibration", "boxes_camera_to_lidar",
           "boxes_lidar_to_camera", "boxes_to_image_bbox", "fov_mask", "observation_angle",
           "wrap_angle", "KittiDetection", "write_detections", "LAYOUT"]

PathLike = str | os.PathLike

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

LAYOUT = """expected KITTI object layout:
  ROOT/ImageSets/<name>.txt          (optional) frame ids, one per line
  ROOT/<split>/velodyne/<id>.bin     or velodyne_reduced/<id>.bin: float32 x y z reflectance
  ROOT/<split>/calib/<id>.txt        P2, R0_rect, Tr_velo_to_cam
  ROOT/<split>/image_2/<id>.png      (only the image size is read)
  ROOT/<split>/label_2/<id>.txt      (training only) KITTI labels"""


class KittiDataError(ValueError):
    """A KITTI file or folder is missing or malformed; the message starts with its path."""


def wrap_angle(angle):
    """Wrap angles (radians, any shape) to ``[-pi, pi)``."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


# -------------------------------------------------------------------------------------- files


def read_velodyne(path: PathLike) -> np.ndarray:
    """Read a KITTI Velodyne scan: little-endian float32 records ``(x, y, z, reflectance)``.

    Returns ``float32 [N, 4]``.  Raises :class:`KittiDataError` naming the file when it is
    missing, empty, not a multiple of 16 bytes, or holds NaN / infinite values.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise KittiDataError(f"{path}: no such Velodyne scan") from None
    except OSError as err:
        raise KittiDataError(f"{path}: cannot read Velodyne scan ({err})") from None
    if not data:
        raise KittiDataError(f"{path}: empty Velodyne scan")
    if len(data) % 16:
        raise KittiDataError(f"{path}: {len(data)} bytes is not a whole number of 16-byte "
                             f"(x, y, z, reflectance float32) points; the file is truncated or not a KITTI .bin")
    points = np.frombuffer(data, dtype="<f4").reshape(-1, 4).astype(np.float32)
    finite = np.isfinite(points).all(1)
    if not finite.all():
        raise KittiDataError(f"{path}: {int((~finite).sum())} point(s) with NaN or infinite values")
    return points


def png_size(path: PathLike) -> tuple[int, int]:
    """``(height, width)`` of a PNG image, read from its IHDR header (no image library).

    Raises :class:`KittiDataError` naming the file when it is missing or not a PNG.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except FileNotFoundError:
        raise KittiDataError(f"{path}: no such image") from None
    except OSError as err:
        raise KittiDataError(f"{path}: cannot read image ({err})") from None
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise KittiDataError(f"{path}: not a PNG image (no PNG signature and IHDR header)")
    length, = struct.unpack(">I", head[8:12])
    width, height = struct.unpack(">II", head[16:24])
    if length != 13 or not (0 < width < 2 ** 31 and 0 < height < 2 ** 31):
        raise KittiDataError(f"{path}: corrupt PNG header (IHDR length {length}, size {width}x{height})")
    return int(height), int(width)


# -------------------------------------------------------------------------------- calibration

# key -> (shape, accepted spellings); the KITTI tracking benchmark writes R_rect / Tr_velo_cam
_CALIB_KEYS = {"P2": ((3, 4), ("P2",)), "R0_rect": ((3, 3), ("R0_rect", "R_rect")),
               "Tr_velo_to_cam": ((3, 4), ("Tr_velo_to_cam", "Tr_velo_cam"))}
_CALIB_WRITE_ORDER = ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo")


def _hom(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, np.ones((len(points), 1))], axis=1)


def _as_points(points, name: str = "points") -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name} must have shape [N, 3+], got {list(arr.shape)}")
    return arr[:, :3]


class Calibration:
    """KITTI camera/LiDAR calibration of one frame.

    ``Calibration(path)`` reads a KITTI calib file (lines ``KEY: v1 v2 ...``; ``P2`` 3x4,
    ``R0_rect`` 3x3 and ``Tr_velo_to_cam`` 3x4 are required, the tracking spellings ``R_rect`` and
    ``Tr_velo_cam`` are accepted); :meth:`from_matrices` builds one from arrays.  Attributes
    ``P2 [3, 4]``, ``R0_rect [3, 3]``, ``Tr_velo_to_cam [3, 4]`` (float64) and ``extra`` (the other
    matrices of the file, kept for :meth:`save`).  Raises :class:`KittiDataError` naming the file
    and the key for a missing, duplicated, non-numeric, wrongly sized or singular matrix.
    """

    def __init__(self, path: PathLike):
        path = Path(path)
        text = read_ascii(path, "calibration file", KittiDataError)
        values: dict[str, np.ndarray] = {}
        for lineno, line in enumerate(text.splitlines(), 1):
            cols = line.split()
            if not cols:
                continue
            key = cols[0].rstrip(":")
            if key in values:
                raise KittiDataError(f"{path}:{lineno}: key {key!r} appears twice")
            try:
                vals = np.array([float(c) for c in cols[1:]], dtype=np.float64)
            except ValueError:
                raise KittiDataError(f"{path}:{lineno}: non-numeric value in {key!r}") from None
            if not np.isfinite(vals).all():
                raise KittiDataError(f"{path}:{lineno}: non-finite value in {key!r}")
            values[key] = vals
        mats = {}
        for key, (shape, names) in _CALIB_KEYS.items():
            found = [n for n in names if n in values]
            if not found:
                raise KittiDataError(f"{path}: missing calibration key {key!r} (have: "
                                     f"{', '.join(values) or 'none'})")
            vals = values[found[0]]
            if vals.size != shape[0] * shape[1]:
                raise KittiDataError(f"{path}: {found[0]!r} must have {shape[0] * shape[1]} values "
                                     f"({shape[0]}x{shape[1]}), got {vals.size}")
            mats[key] = vals.reshape(shape)
        used = {n for _, names in _CALIB_KEYS.values() for n in names}
        extra = {k: v.reshape(3, 4) for k, v in values.items() if k not in used and v.size == 12}
        try:
            self._set(mats["P2"], mats["R0_rect"], mats["Tr_velo_to_cam"], extra)
        except ValueError as err:
            raise KittiDataError(f"{path}: {err}") from None
        self.path: Path | None = path

    @classmethod
    def from_matrices(cls, P2, R0_rect, Tr_velo_to_cam, extra: dict | None = None) -> "Calibration":
        """Build from ``P2 [3, 4]``, ``R0_rect [3, 3]``, ``Tr_velo_to_cam [3, 4]`` (array-likes)."""
        self = cls.__new__(cls)
        mats = []
        for name, m, shape in (("P2", P2, (3, 4)), ("R0_rect", R0_rect, (3, 3)),
                               ("Tr_velo_to_cam", Tr_velo_to_cam, (3, 4))):
            m = np.asarray(m, dtype=np.float64)
            if m.size != shape[0] * shape[1] or not np.isfinite(m).all():
                raise ValueError(f"{name} must be {shape[0]}x{shape[1]} finite values, got shape {list(m.shape)}")
            mats.append(m.reshape(shape))
        extra = {k: np.asarray(v, dtype=np.float64).reshape(3, 4) for k, v in (extra or {}).items()}
        self._set(*mats, extra)
        self.path = None
        return self

    def _set(self, P2, R0, V2C, extra) -> None:
        self.P2, self.R0_rect, self.Tr_velo_to_cam, self.extra = P2, R0, V2C, extra
        lidar_to_rect = np.eye(4)
        lidar_to_rect[:3] = R0 @ V2C
        with np.errstate(all="ignore"):
            scale = max(np.float64(1.0), np.abs(lidar_to_rect).max())   # numpy: overflow gives inf
            det = float(np.linalg.det(lidar_to_rect[:3, :3]))
            ok = np.isfinite(lidar_to_rect).all() and abs(det) > 1e-6 * scale ** 3
            inverse = np.linalg.inv(lidar_to_rect) if ok else None
        if not ok or not np.isfinite(inverse).all():
            raise ValueError(f"R0_rect @ Tr_velo_to_cam is singular or overflows (determinant {det:.3g})")
        if not abs(P2[0, 0]) > 0 or not abs(P2[1, 1]) > 0:
            raise ValueError("P2 has a zero focal length")
        self._l2r = lidar_to_rect
        self._r2l = inverse

    def lidar_to_rect(self, points) -> np.ndarray:
        """LiDAR ``[N, 3+]`` -> rectified camera frame ``float64 [N, 3]`` (extra columns dropped)."""
        pts = _as_points(points)
        return pts @ self._l2r[:3, :3].T + self._l2r[:3, 3]

    def rect_to_lidar(self, points) -> np.ndarray:
        """Rectified camera ``[N, 3]`` -> LiDAR frame ``float64 [N, 3]``; inverse of :meth:`lidar_to_rect`."""
        pts = _as_points(points)
        return pts @ self._r2l[:3, :3].T + self._r2l[:3, 3]

    def rect_to_image(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Rectified camera ``[N, 3]`` -> ``(uv float64 [N, 2] pixels, depth float64 [N])``.

        ``depth`` is the rect-frame z (metres in front of the camera); ``uv`` is meaningless where
        ``depth <= 0`` (behind the camera).
        """
        pts = _as_points(points)
        proj = _hom(pts) @ self.P2.T
        depth = pts[:, 2].copy()
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = proj[:, :2] / proj[:, 2:3]
        return uv, depth

    def lidar_to_image(self, points) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR ``[N, 3+]`` -> ``(uv [N, 2], depth [N])`` as :meth:`rect_to_image`."""
        return self.rect_to_image(self.lidar_to_rect(points))

    def save(self, path: PathLike) -> Path:
        """Write a KITTI calib file (``P0``..``P3``, ``R0_rect``, ``Tr_velo_to_cam``, ``Tr_imu_to_velo``).

        Matrices the calibration lacks are written as ``P2`` (for ``P*``) or identity (``Tr_imu_to_velo``).
        """
        path = Path(path)
        mats = {"P2": self.P2, "R0_rect": self.R0_rect, "Tr_velo_to_cam": self.Tr_velo_to_cam}
        lines = []
        for key in _CALIB_WRITE_ORDER:
            m = mats.get(key, self.extra.get(key))
            if m is None:
                m = self.P2 if key.startswith("P") else np.eye(4)[:3]
            lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()))
        for key, m in self.extra.items():
            if key not in _CALIB_WRITE_ORDER:
                lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in m.ravel()))
        path.write_text("\n".join(lines) + "\n\n", encoding="ascii")
        return path

    def __repr__(self) -> str:
        return f"Calibration({str(self.path) if self.path else 'matrices'})"


# -------------------------------------------------------------------------------------- boxes


def _as_boxes(boxes) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"boxes must have shape [N, 7] (x, y, z, l, w, h, yaw), got {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ValueError("boxes hold NaN or infinite values")
    return arr


def boxes_camera_to_lidar(location, dimensions, rotation_y, calib: Calibration) -> np.ndarray:
    """KITTI camera boxes -> LiDAR boxes ``float64 [N, 7]`` ``(x, y, z, l, w, h, yaw)``.

    ``location [N, 3]``: bottom-face centre in the rect frame; ``dimensions [N, 3]``: ``(h, w, l)``;
    ``rotation_y [N]``.  The centre is lifted by ``h / 2`` and mapped to the LiDAR frame,
    ``yaw = wrap(-rotation_y - pi / 2)`` in ``[-pi, pi)``.
    """
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    if not len(loc) == len(dims) == len(ry):
        raise ValueError(f"location, dimensions and rotation_y disagree on the number of boxes: "
                         f"{len(loc)}, {len(dims)}, {len(ry)}")
    h, w, l = dims[:, 0], dims[:, 1], dims[:, 2]
    centre = loc.copy()
    centre[:, 1] -= h / 2
    xyz = calib.rect_to_lidar(centre)
    return np.concatenate([xyz, np.stack([l, w, h], 1), wrap_angle(-ry - np.pi / 2)[:, None]], axis=1)


def boxes_lidar_to_camera(boxes, calib: Calibration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR boxes ``[N, 7]`` -> ``(location [N, 3], dimensions [N, 3] (h, w, l), rotation_y [N])``.

    Exact inverse of :func:`boxes_camera_to_lidar`; ``rotation_y`` is wrapped to ``[-pi, pi)``.
    """
    b = _as_boxes(boxes)
    loc = calib.lidar_to_rect(b[:, :3])
    loc[:, 1] += b[:, 5] / 2
    dims = b[:, [5, 4, 3]].copy()
    return loc, dims, wrap_angle(-b[:, 6] - np.pi / 2)


def observation_angle(location, rotation_y) -> np.ndarray:
    """KITTI ``alpha``: ``rotation_y - arctan2(x, z)`` of the (bottom-)centre, wrapped to ``[-pi, pi)``."""
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    return wrap_angle(np.asarray(rotation_y, dtype=np.float64) - np.arctan2(loc[:, 0], loc[:, 2]))


_NEAR = 0.1  # metres: corners closer to the camera plane than this are clipped away


def boxes_to_image_bbox(boxes_lidar, calib: Calibration, image_size: Sequence[int] | None) -> np.ndarray:
    """2D image boxes ``float64 [N, 4]`` (left, top, right, bottom) of LiDAR boxes ``[N, 7]``.

    The bounding rectangle of the box's 8 projected corners; the part of a box behind the
    camera is first clipped away at depth 0.1 m (so a box crossing the image plane gets a
    finite, correct rectangle).  With ``image_size = (height, width)`` the rectangle is clipped
    to ``[0, width - 1] x [0, height - 1]``; ``None`` leaves it unclipped.  A box entirely behind
    the camera (or, clipped, entirely outside the image) gets ``[0, 0, 0, 0]``.
    """
    from ..ops.boxes import box_corners

    b = _as_boxes(boxes_lidar)
    n = len(b)
    if n == 0:
        return np.zeros((0, 4))
    corners = np.asarray(_to_numpy(box_corners(_to_tensor(b))), dtype=np.float64).reshape(n, 8, 3)
    rect = calib.lidar_to_rect(corners.reshape(-1, 3)).reshape(n, 8, 3)
    # every corner pair whose segment crosses the near plane contributes its crossing point: the
    # set {front corners} U {crossings} spans the clipped box (its edges are among the pairs, the
    # other pairs' crossings lie inside it), so its projection has the clipped box's extent.
    i, j = np.triu_indices(8, 1)
    za, zb = rect[:, i, 2], rect[:, j, 2]
    cross = (za - _NEAR) * (zb - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(cross, (_NEAR - za) / (zb - za), 0.0)
    crossing = rect[:, i] + s[..., None] * (rect[:, j] - rect[:, i])
    pts = np.concatenate([rect, crossing], axis=1)                     # [N, 36, 3]
    valid = np.concatenate([rect[:, :, 2] >= _NEAR, cross], axis=1)    # [N, 36]
    uv, _ = calib.rect_to_image(np.where(valid[..., None], pts, [0.0, 0.0, 1.0]).reshape(-1, 3))
    uv = uv.reshape(n, -1, 2)
    big = np.inf
    lo = np.where(valid[..., None], uv, big).min(1)
    hi = np.where(valid[..., None], uv, -big).max(1)
    out = np.concatenate([lo, hi], axis=1)
    seen = valid.any(1)
    if image_size is not None:
        height, width = int(image_size[0]), int(image_size[1])
        inside = seen & (out[:, 2] >= 0) & (out[:, 0] <= width - 1) & (out[:, 3] >= 0) & (out[:, 1] <= height - 1)
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, width - 1)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, height - 1)
        seen = inside
    out[~seen] = 0.0
    return out


def _to_tensor(a: np.ndarray):
    import torch
    return torch.as_tensor(a)


def _to_numpy(t) -> np.ndarray:
    return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def fov_mask(points, calib: Calibration, image_size: Sequence[int]) -> np.ndarray:
    """``bool [N]``: LiDAR points ``[N, 3+]`` in front of the camera (depth > 0) whose projection
    falls inside an image of ``image_size = (height, width)`` (``0 <= u < width``, ``0 <= v < height``)."""
    uv, depth = calib.lidar_to_image(points)
    height, width = int(image_size[0]), int(image_size[1])
    with np.errstate(invalid="ignore"):
        return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


# ----------------------------------------------------------------------------------- data set


class KittiDetection:
    """KITTI object-detection frames of one split (a map-style data set, no torch needed).

    ``root``: the folder holding ``training/`` and/or ``testing/`` (see :data:`LAYOUT`).
    ``split``: ``"training"`` or ``"testing"`` (any sub-folder name).  ``imageset``: a name
    (``"train"`` -> ``ROOT/ImageSets/train.txt``) or a path to a text file of frame ids; ``None``
    takes every ``.bin`` of the Velodyne folder.  ``velodyne``: ``"auto"`` (``velodyne_reduced/``
    when present, else ``velodyne/``), ``"velodyne"`` or ``"velodyne_reduced"``.  ``image_size``:
    ``(height, width)`` to use when ``image_2/`` is absent (otherwise each PNG header is read).

    ``ds[i]`` is a dict: ``frame_id`` (str), ``points`` float32 ``[N, 4]``, ``calib``
    (:class:`Calibration`), ``image_size`` ``(height, width)``, and when ``label_2/`` exists
    ``annotation`` (the :func:`read_label` dict, DontCare included), ``gt_boxes`` float64
    ``[M, 7]`` LiDAR boxes and ``gt_names`` ``[M]`` of the objects that are not DontCare.
    """

    def __init__(self, root: PathLike, split: str = "training", imageset: str | None = None,
                 velodyne: str = "auto", image_size: Sequence[int] | None = None):
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise KittiDataError(f"{self.root}: KITTI root folder not found\n{LAYOUT}")
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise KittiDataError(f"{self.split_dir}: split folder not found\n{LAYOUT}")
        if velodyne == "auto":
            velodyne = "velodyne_reduced" if (self.split_dir / "velodyne_reduced").is_dir() else "velodyne"
        if velodyne not in ("velodyne", "velodyne_reduced"):
            raise ValueError(f"velodyne must be 'auto', 'velodyne' or 'velodyne_reduced', got {velodyne!r}")
        self.velodyne_dir = self.split_dir / velodyne
        self.calib_dir = self.split_dir / "calib"
        self.image_dir = self.split_dir / "image_2"
        self.label_dir = self.split_dir / "label_2"
        for folder in (self.velodyne_dir, self.calib_dir):
            if not folder.is_dir():
                raise KittiDataError(f"{folder}: folder not found\n{LAYOUT}")
        self.fixed_image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        if self.fixed_image_size is None and not self.image_dir.is_dir():
            raise KittiDataError(f"{self.image_dir}: folder not found (pass image_size=(375, 1242) to "
                                 f"do without images)\n{LAYOUT}")
        self.has_labels = self.label_dir.is_dir()
        if imageset is None:
            self.frame_ids = sorted(p.stem for p in self.velodyne_dir.glob("*.bin"))
            if not self.frame_ids:
                raise KittiDataError(f"{self.velodyne_dir}: no .bin scans\n{LAYOUT}")
        else:
            self.frame_ids = self._read_imageset(imageset)
            missing = [f for f in self.frame_ids if not (self.velodyne_dir / f"{f}.bin").is_file()]
            if missing:
                raise KittiDataError(f"{self.velodyne_dir}: {len(missing)} frame(s) of the image set are "
                                     f"missing, e.g. {missing[0]}.bin")

    def _read_imageset(self, imageset: str) -> list[str]:
        path = Path(imageset)
        if not (path.suffix == ".txt" and path.is_file()):
            path = self.root / "ImageSets" / f"{imageset}.txt"
        text = read_ascii(path, "image set", KittiDataError, f"\n{LAYOUT}")
        ids = [line.strip() for line in text.splitlines() if line.strip()]
        bad = [i for i in ids if not i.replace("_", "").isalnum()]
        if bad:
            raise KittiDataError(f"{path}: invalid frame id {bad[0]!r}")
        return ids

    def __len__(self) -> int:
        return len(self.frame_ids)

    def image_size(self, frame_id: str) -> tuple[int, int]:
        return self.fixed_image_size or png_size(self.image_dir / f"{frame_id}.png")

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        fid = self.frame_ids[index]
        calib = Calibration(self.calib_dir / f"{fid}.txt")
        item = {"frame_id": fid, "points": read_velodyne(self.velodyne_dir / f"{fid}.bin"),
                "calib": calib, "image_size": self.image_size(fid)}
        if self.has_labels:
            ann = read_label(self.label_dir / f"{fid}.txt")
            keep = ann["name"] != "DontCare"
            item["annotation"] = ann
            item["gt_boxes"] = boxes_camera_to_lidar(ann["location"][keep], ann["dimensions"][keep],
                                                     ann["rotation_y"][keep], calib)
            item["gt_names"] = ann["name"][keep]
        return item

    def __repr__(self) -> str:
        return f"KittiDetection({str(self.root)!r}, split={self.split!r}, {len(self)} frames, {self.velodyne_dir.name})"


# ------------------------------------------------------------------------------------ results


def write_detections(path: PathLike, boxes_lidar, names, scores, calib: Calibration,
                     image_size: Sequence[int]) -> Path:
    """Write one frame's detections as a KITTI result file (16 columns, via :func:`write_label`).

    ``boxes_lidar [K, 7]`` LiDAR boxes, ``names [K]`` KITTI types, ``scores [K]``.  Truncation and
    occlusion are written as -1 (unknown), ``alpha`` is the observation angle, the 2D box the
    clipped projection of the 3D box (:func:`boxes_to_image_bbox`).  ``K = 0`` writes an empty file.
    """
    boxes = _as_boxes(np.asarray(boxes_lidar, dtype=np.float64).reshape(-1, 7))
    names = np.asarray(names, dtype=object).reshape(-1)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if not len(boxes) == len(names) == len(scores):
        raise ValueError(f"boxes, names and scores disagree on the number of detections: "
                         f"{len(boxes)}, {len(names)}, {len(scores)}")
    unknown = sorted({str(n) for n in names if n not in CLASSES})
    if unknown:
        raise ValueError(f"unknown KITTI object type(s) {unknown}; expected one of {', '.join(CLASSES)}")
    if not np.isfinite(scores).all():
        raise ValueError("scores hold NaN or infinite values")
    ann = empty_annotation(len(boxes))
    loc, dims, ry = boxes_lidar_to_camera(boxes, calib)
    ann.update(name=names, truncated=np.full(len(boxes), -1.0), occluded=np.full(len(boxes), -1, np.int64),
               alpha=observation_angle(loc, ry), bbox=boxes_to_image_bbox(boxes, calib, image_size),
               dimensions=dims, location=loc, rotation_y=ry, score=scores)
    write_label(path, ann, with_score=True)
    return Path(path)
