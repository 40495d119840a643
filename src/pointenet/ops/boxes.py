"""3D and bird's-eye-view (BEV) box operations for LiDAR object detection, in pure PyTorch.

Conventions (fixed; the detection code relies on them):

- A LiDAR-frame 3D box is ``[..., 7]`` = ``(x, y, z, l, w, h, yaw)``: ``(x, y, z)`` the geometric
  centre, ``l`` the extent along the heading, ``w`` across it, ``h`` vertical, ``yaw`` the
  counter-clockwise rotation about ``+z`` measured from ``+x`` (the OpenPCDet convention).
- A BEV box is ``[..., 5]`` = ``(x, y, l, w, yaw)``. Every function that takes BEV boxes also
  accepts ``[..., 7]`` boxes and uses their columns 0, 1, 3, 4, 6.
- Corners are listed counter-clockwise seen from above, starting front-right:
  ``(+l/2, -w/2), (+l/2, +w/2), (-l/2, +w/2), (-l/2, -w/2)`` in the box frame.

Overlaps are computed exactly: the intersection of two rotated rectangles is obtained by
Sutherland-Hodgman clipping of one by the four edge half-planes of the other, and its area by the
shoelace formula, in float64, vectorised over all pairs (pairs whose axis-aligned bounds do not
overlap are skipped; the rest are processed in bounded chunks).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ._checks import check_boxes
from .angles import limit_period  # noqa: F401  (a box op too: pointenet.ops.boxes.limit_period)

#: Box pairs clipped at once by default: small blocks stay in cache on CPU, large ones keep a GPU
#: busy (both bound the float64 temporaries to a few tens of MiB at most).
CPU_PAIRS = 1 << 13
CUDA_PAIRS = 1 << 18
#: Entries of an ``[N, M]`` pair matrix screened (bounds test) at once.
_MATRIX_BLOCK = 1 << 20
#: Score-sorted boxes resolved together by :func:`nms_rotated`.
_NMS_BLOCK = 512
#: Point-box tests evaluated at once by :func:`points_in_boxes`.
DEFAULT_POINT_BLOCK = 1 << 20


# --------------------------------------------------------------- validation and small helpers

def _bev(boxes: torch.Tensor) -> torch.Tensor:
    """``[..., 5|7]`` -> ``[..., 5]`` (x, y, l, w, yaw)."""
    if boxes.shape[-1] == 7:
        return boxes[..., [0, 1, 3, 4, 6]]
    return boxes


def _result_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def enlarge_boxes(boxes: torch.Tensor, margin) -> torch.Tensor:
    """Grow every box's sizes by ``margin`` (each face moves out by ``margin / 2``).

    Args:
        boxes: ``[..., 7]`` 3D boxes or ``[..., 5]`` BEV boxes.
        margin: a float or a tensor broadcastable to the size columns: ``[3]`` (l, w, h) for 3D
            boxes, ``[2]`` (l, w) for BEV boxes, or per box ``[..., 3|2]``. Negative margins
            shrink; sizes are floored at 0.

    Returns:
        a new tensor shaped like ``boxes``; centres and yaw unchanged.
    """
    check_boxes(boxes, "boxes", (5, 7))
    cols = slice(3, 6) if boxes.shape[-1] == 7 else slice(2, 4)
    out = boxes.clone()
    margin = torch.as_tensor(margin, dtype=boxes.dtype, device=boxes.device)
    out[..., cols] = (boxes[..., cols] + margin).clamp_min(0.0)
    return out


# ------------------------------------------------------------------------------------ corners

_SIGN_L = (0.5, 0.5, -0.5, -0.5)
_SIGN_W = (-0.5, 0.5, 0.5, -0.5)


def bev_corners(boxes: torch.Tensor) -> torch.Tensor:
    """The four BEV corners of each box, counter-clockwise from the front-right corner.

    Args:
        boxes: ``[..., 5]`` (x, y, l, w, yaw) or ``[..., 7]`` float boxes.

    Returns:
        ``[..., 4, 2]`` corner (x, y), same dtype.
    """
    if boxes.shape[-1] not in (5, 7):
        raise ValueError(f"boxes must have shape [..., 5|7], got {list(boxes.shape)}")
    x, y, l, w, yaw = _bev(boxes).unbind(-1)
    sl = boxes.new_tensor(_SIGN_L)
    sw = boxes.new_tensor(_SIGN_W)
    dl = l.unsqueeze(-1) * sl
    dw = w.unsqueeze(-1) * sw
    c, s = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)
    cx = x.unsqueeze(-1) + dl * c - dw * s
    cy = y.unsqueeze(-1) + dl * s + dw * c
    return torch.stack([cx, cy], -1)


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """The eight corners of each 3D box.

    Corners 0-3 are the bottom face (``z - h/2``) and 4-7 the top face (``z + h/2``), each in the
    counter-clockwise BEV order of :func:`bev_corners`; corner ``i + 4`` is above corner ``i``.

    Args:
        boxes: ``[..., 7]`` float boxes.

    Returns:
        ``[..., 8, 3]`` corner (x, y, z), same dtype.
    """
    if boxes.shape[-1] != 7:
        raise ValueError(f"boxes must have shape [..., 7], got {list(boxes.shape)}")
    xy = bev_corners(boxes)
    half = boxes[..., 5:6] / 2
    z0 = (boxes[..., 2:3] - half).unsqueeze(-1).expand(*xy.shape[:-1], 1)
    z1 = (boxes[..., 2:3] + half).unsqueeze(-1).expand(*xy.shape[:-1], 1)
    return torch.cat([torch.cat([xy, z0], -1), torch.cat([xy, z1], -1)], -2)


# ---------------------------------------------------------------------------- points in boxes

def _points_in_boxes_block(points: torch.Tensor, boxes: torch.Tensor, cos: torch.Tensor,
                           sin: torch.Tensor, eps: float) -> torch.Tensor:
    """``points [n, 3]`` float64, ``boxes [M, 7]`` float64 -> bool ``[n, M]``."""
    rel = points.unsqueeze(1) - boxes[:, :3]                      # [n, M, 3]
    lx = rel[..., 0] * cos + rel[..., 1] * sin
    ly = rel[..., 1] * cos - rel[..., 0] * sin
    half = boxes[:, 3:6] / 2 + eps
    return (lx.abs() <= half[:, 0]) & (ly.abs() <= half[:, 1]) & (rel[..., 2].abs() <= half[:, 2])


def _point_chunks(points: torch.Tensor, boxes: torch.Tensor, eps: float, max_block: int):
    """Yield ``(start, mask [n, M])`` blocks of the point-in-box matrix."""
    p = points[:, :3].detach().double()
    b = boxes.detach().double()
    cos, sin = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    chunk = max(1, max_block // max(1, b.shape[0]))
    for start in range(0, p.shape[0], chunk):
        yield start, _points_in_boxes_block(p[start:start + chunk], b, cos, sin, eps)


def _check_points_boxes(points: torch.Tensor, boxes: torch.Tensor) -> None:
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] < 3:
        got = list(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ValueError(f"points must be a [N, 3+] tensor, got {got}")
    if not points.is_floating_point() or not torch.isfinite(points[:, :3]).all():
        raise ValueError("points must be floating point with finite coordinates")
    check_boxes(boxes, "boxes", (7,), ndim=2)
    if points.device != boxes.device:
        raise ValueError(f"points on {points.device} but boxes on {boxes.device}")


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, eps: float = 1e-5,
                    max_block: int = DEFAULT_POINT_BLOCK) -> torch.Tensor:
    """Which points lie inside which 3D boxes.

    A point on a face counts as inside: the test is ``|local coordinate| <= size / 2 + eps``
    along each box axis, computed in float64. Points are processed in chunks so that at most
    ``max_block`` point-box pairs are held at once.

    Args:
        points: ``[N, 3+]`` float points (columns beyond the third, e.g. intensity, are ignored).
        boxes: ``[M, 7]`` float boxes, same device.
        eps: boundary tolerance in the units of the coordinates (metres).
        max_block: maximum number of point-box pairs evaluated at once.

    Returns:
        ``[N, M]`` bool.
    """
    _check_points_boxes(points, boxes)
    out = torch.zeros(points.shape[0], boxes.shape[0], dtype=torch.bool, device=points.device)
    if out.numel() == 0:
        return out
    for start, mask in _point_chunks(points, boxes, eps, max_block):
        out[start:start + mask.shape[0]] = mask
    return out


def points_in_boxes_index(points: torch.Tensor, boxes: torch.Tensor, eps: float = 1e-5,
                          max_block: int = DEFAULT_POINT_BLOCK) -> torch.Tensor:
    """The first box (lowest index) containing each point, or -1.

    Same inside test and chunking as :func:`points_in_boxes`; the ``[N, M]`` matrix is never held
    whole.

    Args:
        points: ``[N, 3+]`` float points.
        boxes: ``[M, 7]`` float boxes, same device.

    Returns:
        ``[N]`` int64 box indices, ``-1`` for points in no box.
    """
    _check_points_boxes(points, boxes)
    out = torch.full((points.shape[0],), -1, dtype=torch.long, device=points.device)
    if boxes.shape[0] == 0 or points.shape[0] == 0:
        return out
    for start, mask in _point_chunks(points, boxes, eps, max_block):
        first = mask.to(torch.uint8).argmax(1)           # first maximal index
        out[start:start + mask.shape[0]] = torch.where(mask.any(1), first, -1)
    return out


# ------------------------------------------------------- exact rotated-rectangle intersection

def _shoelace(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Signed area of closed polygons with vertex coordinates ``x, y [P, V]`` (repeated vertices
    allowed) -> ``[P]``."""
    return 0.5 * (x * y.roll(-1, 1) - x.roll(-1, 1) * y).sum(1)


def _compact(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor, size: int):
    """Keep the valid vertices of ``x, y [P, V]`` in order, padded with the last kept vertex.

    Returns ``x, y [P, size]``. Repeated vertices add zero-length edges, which neither the
    clipping nor the shoelace formula notice; a polygon with no valid vertex collapses onto one
    point (area 0).
    """
    P, V = valid.shape
    pos = valid.cumsum(1) - 1
    dest = torch.where(valid & (pos < size), pos, size)                 # column ``size``: discard
    src = torch.arange(V, device=x.device).expand(P, V)
    idx = torch.zeros(P, size + 1, dtype=torch.long, device=x.device).scatter_(1, dest, src)
    idx = idx[:, :size].cummax(1).values         # unwritten slots (all zero) repeat the last vertex
    return x.gather(1, idx), y.gather(1, idx)


def _clip_area(x: torch.Tensor, y: torch.Tensor, hl: torch.Tensor, hw: torch.Tensor) -> torch.Tensor:
    """Area of a convex polygon's intersection with the rectangle ``|x| <= hl, |y| <= hw``.

    Sutherland-Hodgman: the polygon is clipped by the four half-planes in turn. A convex polygon
    clipped by ``k`` half-planes has at most ``V + k`` vertices, so the buffers stay fixed-size.

    Args:
        x, y: ``[P, 4]`` float64 vertices of counter-clockwise convex quadrilaterals.
        hl, hw: ``[P, 1]`` float64 half sizes of the rectangles.

    Returns:
        ``[P]`` float64, >= 0.
    """
    for k in range(4):
        along_x = k % 2 == 0
        xn, yn = x.roll(-1, 1), y.roll(-1, 1)
        coord, coord_n, other, other_n = (x, xn, y, yn) if along_x else (y, yn, x, xn)
        bound = hl if along_x else hw
        if k < 2:
            d, d_next = bound - coord, bound - coord_n                     # >= 0 inside
        else:
            d, d_next = bound + coord, bound + coord_n
        inside = d >= 0
        crosses = inside != (d_next >= 0)
        t = d / torch.where(crosses, d - d_next, 1.0)                      # in [0, 1] if crosses
        line = (bound if k < 2 else -bound).expand_as(coord)               # the hit lies on it
        hit = other + t * (other_n - other)
        hx, hy = (line, hit) if along_x else (hit, line)
        cx = torch.stack([x, hx], 2).flatten(1)
        cy = torch.stack([y, hy], 2).flatten(1)
        x, y = _compact(cx, cy, torch.stack([inside, crosses], 2).flatten(1), x.shape[1] + 1)
    return _shoelace(x, y).clamp_min(0.0)


_SL = torch.tensor(_SIGN_L, dtype=torch.float64)
_SW = torch.tensor(_SIGN_W, dtype=torch.float64)


def _pair_area(a5: torch.Tensor, b5: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of row-wise pairs ``a5 [P, 5]``, ``b5 [P, 5]`` float64 -> ``[P]``.

    ``a`` is expressed in ``b``'s frame (centre at the origin, axes along ``b``'s sides), so ``b``
    becomes an axis-aligned rectangle and large coordinates cost no precision.
    """
    dx, dy = a5[:, 0] - b5[:, 0], a5[:, 1] - b5[:, 1]
    cb, sb = torch.cos(b5[:, 4]), torch.sin(b5[:, 4])
    cx, cy = (dx * cb + dy * sb).unsqueeze(1), (dy * cb - dx * sb).unsqueeze(1)
    rel = a5[:, 4] - b5[:, 4]
    c, s = torch.cos(rel).unsqueeze(1), torch.sin(rel).unsqueeze(1)
    dl = a5[:, 2:3] * _SL.to(a5.device)
    dw = a5[:, 3:4] * _SW.to(a5.device)
    x, y = cx + dl * c - dw * s, cy + dl * s + dw * c
    area = _clip_area(x, y, b5[:, 2:3] / 2, b5[:, 3:4] / 2)
    return torch.minimum(area, torch.minimum(a5[:, 2] * a5[:, 3], b5[:, 2] * b5[:, 3]))


def _half_extent(b5: torch.Tensor) -> torch.Tensor:
    """Half sizes ``[..., 2]`` of the axis-aligned bounds of BEV boxes ``[..., 5]``."""
    c, s = torch.cos(b5[..., 4]).abs(), torch.sin(b5[..., 4]).abs()
    hl, hw = b5[..., 2] / 2, b5[..., 3] / 2
    return torch.stack([hl * c + hw * s, hl * s + hw * c], -1)


def _bounds(b5: torch.Tensor) -> torch.Tensor:
    """Axis-aligned bounds ``[..., 4]`` float32 (centre x, y, half extents x, y) for screening."""
    b5 = b5.detach()
    return torch.cat([b5[..., :2], _half_extent(b5)], -1).float()


def _near_pairs(a5: torch.Tensor, b5: torch.Tensor, max_pairs: int, upper: bool = False):
    """Yield index chunks ``(i, j)`` (each at most ``max_pairs`` long, row-major order) of the pairs
    of ``a5 [N, 5]`` and ``b5 [M, 5]`` whose axis-aligned bounds overlap.

    The screening runs in float32 with a conservative slack, so no overlapping pair is missed (a
    few touching or barely separated ones may come through; their area computes to 0). With
    ``upper`` (``a5`` and ``b5`` the same boxes), only pairs ``j > i`` are yielded.
    """
    N, M = a5.shape[0], b5.shape[0]
    if N == 0 or M == 0:
        return
    ba, bb = _bounds(a5), _bounds(b5)
    slack = 1e-5 * (1.0 + max(float(ba.abs().max()), float(bb.abs().max())))
    rows = max(1, _MATRIX_BLOCK // M)
    cols = torch.arange(M, device=a5.device)
    for r0 in range(0, N, rows):
        br = ba[r0:r0 + rows]
        gap_x = (br[:, None, 0] - bb[None, :, 0]).abs_().sub_(br[:, None, 2]).sub_(bb[None, :, 2])
        gap_y = (br[:, None, 1] - bb[None, :, 1]).abs_().sub_(br[:, None, 3]).sub_(bb[None, :, 3])
        near = (gap_x < slack) & (gap_y < slack)
        if upper:
            near &= cols[None, :] > (r0 + torch.arange(br.shape[0], device=a5.device))[:, None]
        ii, jj = near.nonzero(as_tuple=True)
        for c0 in range(0, ii.numel(), max_pairs):
            yield ii[c0:c0 + max_pairs] + r0, jj[c0:c0 + max_pairs]


def _inter_matrix(a5: torch.Tensor, b5: torch.Tensor, max_pairs: int | None) -> torch.Tensor:
    """BEV intersection areas of all pairs, float64 ``[N, M]`` (pairs with disjoint bounds skipped)."""
    out = torch.zeros(a5.shape[0], b5.shape[0], dtype=torch.float64, device=a5.device)
    for i, j in _near_pairs(a5, b5, _pairs(max_pairs, a5.device)):
        out[i, j] = _pair_area(a5[i], b5[j])
    return out


def _inter_aligned(a5: torch.Tensor, b5: torch.Tensor, max_pairs: int | None) -> torch.Tensor:
    """BEV intersection areas of row-wise pairs, float64 ``[N]``."""
    max_pairs = _pairs(max_pairs, a5.device)
    parts = [_pair_area(a5[s:s + max_pairs], b5[s:s + max_pairs])
             for s in range(0, a5.shape[0], max_pairs)]
    return torch.cat(parts) if parts else a5.new_zeros(0)


def _pairs(max_pairs: int | None, device: torch.device) -> int:
    if max_pairs is None:
        return CUDA_PAIRS if device.type == "cuda" else CPU_PAIRS
    if max_pairs < 1:
        raise ValueError(f"max_pairs must be >= 1, got {max_pairs}")
    return int(max_pairs)


def _ratio(inter: torch.Tensor, union: torch.Tensor) -> torch.Tensor:
    """``inter / union`` in [0, 1], 0 where the union is empty (zero-size boxes)."""
    ok = union > 0
    return torch.where(ok, inter / torch.where(ok, union, torch.ones_like(union)),
                       torch.zeros_like(inter)).clamp_(0.0, 1.0)


def _prepare_pair(a: torch.Tensor, b: torch.Tensor, dims: tuple[int, ...], aligned: bool):
    check_boxes(a, "a", dims, ndim=2)
    check_boxes(b, "b", dims, ndim=2)
    if a.device != b.device:
        raise ValueError(f"a on {a.device} but b on {b.device}")
    if aligned and a.shape[0] != b.shape[0]:
        raise ValueError(f"aligned IoU needs as many rows in a as in b, got {a.shape[0]} and {b.shape[0]}")
    return a.double(), b.double(), _result_dtype(a, b)


# ---------------------------------------------------------------------------------------- IoU

def bev_iou(a: torch.Tensor, b: torch.Tensor, max_pairs: int | None = None) -> torch.Tensor:
    """Rotated BEV IoU of all pairs, by exact polygon intersection.

    Args:
        a: ``[N, 5|7]`` float boxes; b: ``[M, 5|7]`` float boxes, same device.
        max_pairs: overlapping pairs clipped at once (memory bound); default 8192 on CPU
            (cache friendly), 262144 on CUDA.

    Returns:
        ``[N, M]`` IoU in ``[0, 1]``, dtype promoted from ``a`` and ``b``. Pairs involving a
        zero-area box have IoU 0.
    """
    a, b, dtype = _prepare_pair(a, b, (5, 7), aligned=False)
    a5, b5 = _bev(a), _bev(b)
    inter = _inter_matrix(a5, b5, max_pairs)
    area_a, area_b = a5[:, 2] * a5[:, 3], b5[:, 2] * b5[:, 3]
    return _ratio(inter, area_a[:, None] + area_b[None, :] - inter).to(dtype)


def bev_iou_aligned(a: torch.Tensor, b: torch.Tensor, max_pairs: int | None = None) -> torch.Tensor:
    """Rotated BEV IoU of row-wise pairs ``(a[i], b[i])``.

    Args:
        a, b: ``[N, 5|7]`` float boxes, same device.

    Returns:
        ``[N]`` IoU, equal to the diagonal of ``bev_iou(a, b)``.
    """
    a, b, dtype = _prepare_pair(a, b, (5, 7), aligned=True)
    a5, b5 = _bev(a), _bev(b)
    inter = _inter_aligned(a5, b5, max_pairs)
    return _ratio(inter, a5[:, 2] * a5[:, 3] + b5[:, 2] * b5[:, 3] - inter).to(dtype)


def _height_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Vertical overlap of broadcastable ``[..., 7]`` boxes (z is the centre)."""
    top = torch.minimum(a[..., 2] + a[..., 5] / 2, b[..., 2] + b[..., 5] / 2)
    bottom = torch.maximum(a[..., 2] - a[..., 5] / 2, b[..., 2] - b[..., 5] / 2)
    return (top - bottom).clamp_min(0.0)


def _volume(boxes: torch.Tensor) -> torch.Tensor:
    return boxes[..., 3] * boxes[..., 4] * boxes[..., 5]


def iou_3d(a: torch.Tensor, b: torch.Tensor, max_pairs: int | None = None) -> torch.Tensor:
    """3D IoU of all pairs of yaw-rotated boxes: BEV intersection area x vertical overlap.

    Args:
        a: ``[N, 7]`` float boxes; b: ``[M, 7]`` float boxes, same device.

    Returns:
        ``[N, M]`` IoU in ``[0, 1]``, dtype promoted from ``a`` and ``b``; 0 for zero-volume boxes.
    """
    a, b, dtype = _prepare_pair(a, b, (7,), aligned=False)
    inter = _inter_matrix(_bev(a), _bev(b), max_pairs) * _height_overlap(a[:, None], b[None])
    union = _volume(a)[:, None] + _volume(b)[None, :] - inter
    return _ratio(inter, union).to(dtype)


def iou_3d_aligned(a: torch.Tensor, b: torch.Tensor, max_pairs: int | None = None) -> torch.Tensor:
    """3D IoU of row-wise pairs ``(a[i], b[i])``.

    Args:
        a, b: ``[N, 7]`` float boxes, same device.

    Returns:
        ``[N]`` IoU, equal to the diagonal of ``iou_3d(a, b)``.
    """
    a, b, dtype = _prepare_pair(a, b, (7,), aligned=True)
    inter = _inter_aligned(_bev(a), _bev(b), max_pairs) * _height_overlap(a, b)
    return _ratio(inter, _volume(a) + _volume(b) - inter).to(dtype)


# ---------------------------------------------------------------------------------------- NMS

def nms_rotated(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
                max_out: int | None = None, max_pairs: int | None = None) -> torch.Tensor:
    """Greedy non-maximum suppression by rotated BEV IoU.

    Boxes are visited by descending score (equal scores: lower index first); a box is kept unless
    its BEV IoU with an already kept box is strictly greater than ``iou_threshold``. The sorted
    boxes are taken in blocks of ``_NMS_BLOCK``: each block's IoUs with the boxes kept so far and
    among themselves are computed at once (pairs with disjoint axis-aligned bounds are skipped)
    and the greedy pass runs over them; IoUs of boxes already suppressed with later blocks, and
    of blocks after ``max_out`` boxes are kept, are never computed.

    Args:
        boxes: ``[N, 5|7]`` float boxes.
        scores: ``[N]`` float scores, same device.
        iou_threshold: suppression threshold.
        max_out: keep at most this many boxes (``None``: no limit).

    Returns:
        ``[K]`` int64 indices into ``N`` of the kept boxes, by descending score, on ``boxes``' device.
    """
    check_boxes(boxes, "boxes", (5, 7), ndim=2)
    if not isinstance(scores, torch.Tensor) or scores.shape != (boxes.shape[0],):
        got = list(scores.shape) if isinstance(scores, torch.Tensor) else type(scores).__name__
        raise ValueError(f"scores must have shape [{boxes.shape[0]}], got {got}")
    if torch.isnan(scores).any():
        raise ValueError("scores hold NaN")
    if math.isnan(iou_threshold):
        raise ValueError("iou_threshold is NaN")
    if max_out is not None and max_out < 0:
        raise ValueError(f"max_out must be >= 0, got {max_out}")
    N = boxes.shape[0]
    if N == 0 or max_out == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores.detach(), descending=True, stable=True).indices
    if iou_threshold < 0:                    # every IoU (>= 0) exceeds it: the best box suppresses all
        return order[:1]
    b5 = _bev(boxes.detach()[order].double())
    keep = _greedy_blocks(b5, iou_threshold, N if max_out is None else max_out, max_pairs)
    return order[keep]


def _greedy_blocks(b5: torch.Tensor, thr: float, limit: int, max_pairs: int | None) -> torch.Tensor:
    """Greedy NMS over score-sorted BEV boxes ``[N, 5]`` float64 -> kept positions ``[K]`` int64."""
    N = b5.shape[0]
    area = b5[:, 2] * b5[:, 3]
    kept: list[torch.Tensor] = []
    n_kept = 0
    for s in range(0, N, _NMS_BLOCK):
        blk, blk_area = b5[s:s + _NMS_BLOCK], area[s:s + _NMS_BLOCK]
        alive = torch.ones(blk.shape[0], dtype=torch.bool, device=b5.device)
        if n_kept:
            prev = torch.cat(kept)
            inter = _inter_matrix(blk, b5[prev], max_pairs)
            alive = ~(_ratio(inter, blk_area[:, None] + area[prev][None, :] - inter) > thr).any(1)
        local = _greedy(*_suppression_lists(blk, thr, max_pairs), ~alive.cpu().numpy(), limit - n_kept)
        kept.append(torch.as_tensor(local, dtype=torch.long, device=b5.device) + s)
        n_kept += len(local)
        if n_kept >= limit:
            break
    return torch.cat(kept)


def _suppression_lists(b5: torch.Tensor, thr: float, max_pairs: int | None):
    """The pairs ``i < j`` of score-sorted boxes with ``IoU > thr`` (``thr >= 0``), as CSR numpy
    arrays ``(offsets [N + 1], columns)``; only pairs with overlapping bounds are clipped."""
    N = b5.shape[0]
    area = b5[:, 2] * b5[:, 3]
    rows, cols = [], []
    for i, j in _near_pairs(b5, b5, _pairs(max_pairs, b5.device), upper=True):
        inter = _pair_area(b5[i], b5[j])
        over = _ratio(inter, area[i] + area[j] - inter) > thr
        rows.append(i[over])
        cols.append(j[over])
    if not rows:
        return np.zeros(N + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    rows_np = torch.cat(rows).cpu().numpy()                  # row-major: already sorted by row
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows_np, minlength=N))])
    return offsets, torch.cat(cols).cpu().numpy()


def _greedy(offsets: np.ndarray, cols: np.ndarray, suppressed: np.ndarray, max_out: int) -> list[int]:
    """Greedy pass over score-sorted boxes given who suppresses whom (CSR, ``j > i`` only) and
    which are suppressed already (bool ``[N]``, updated in place)."""
    N = offsets.shape[0] - 1
    keep: list[int] = []
    for i in range(N):
        if suppressed[i]:
            continue
        keep.append(i)
        if len(keep) >= max_out:
            break
        suppressed[cols[offsets[i]:offsets[i + 1]]] = True
    return keep


#: Names that moved to :mod:`pointenet.models.detector.coders`; importable from here until the
#: next release.
_MOVED = ("BinBasedCoder", "ResidualCoder")


def __getattr__(name: str):
    """The names of :data:`_MOVED`, from their home (imported on first use)."""
    if name in _MOVED:
        from ..models.detector import coders
        return getattr(coders, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
