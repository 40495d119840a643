"""Box ops against independent oracles: shapely polygons, numpy frame transforms, loop NMS."""

import math

import numpy as np
import pytest
import torch

from pointenet.models.detector.coders import BinBasedCoder, ResidualCoder
from pointenet.ops.boxes import (bev_corners, bev_iou, bev_iou_aligned, box_corners, enlarge_boxes, iou_3d,
                                 iou_3d_aligned, limit_period, nms_rotated, points_in_boxes,
                                 points_in_boxes_index)

shapely = pytest.importorskip("shapely")
from shapely.geometry import Polygon  # noqa: E402


# ---------------------------------------------------------------- oracles and generators

def np_bev_corners(b: np.ndarray) -> np.ndarray:
    """[N, 5] (x, y, l, w, yaw) -> [N, 4, 2], counter-clockwise, by explicit rotation matrices."""
    local = np.array([[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5]])
    out = []
    for x, y, l, w, r in b:
        rot = np.array([[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]])
        out.append((local * [l, w]) @ rot.T + [x, y])
    return np.array(out).reshape(-1, 4, 2)


def shapely_inter_union(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    pa, pb = Polygon(np_bev_corners(a[None])[0]), Polygon(np_bev_corners(b[None])[0])
    inter = pa.intersection(pb).area
    return inter, pa.area + pb.area - inter


def shapely_iou(a: np.ndarray, b: np.ndarray) -> float:
    inter, union = shapely_inter_union(a, b)
    return inter / union if union > 0 else 0.0


def random_bev(n: int, gen: np.random.Generator, spread: float = 2.0) -> np.ndarray:
    return np.column_stack([gen.uniform(-spread, spread, (n, 2)), gen.uniform(0.2, 4.0, (n, 2)),
                            gen.uniform(-math.pi, math.pi, n)])


def random_3d(n: int, gen: np.random.Generator, spread: float = 2.0) -> np.ndarray:
    bev = random_bev(n, gen, spread)
    return np.column_stack([bev[:, :2], gen.uniform(-1, 1, n), bev[:, 2:4], gen.uniform(0.2, 2.0, n),
                            bev[:, 4]])


def hard_pairs(gen: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Degenerate-prone pairs: equal yaw (parallel edges), grid-aligned coincident edges, same
    centre, identical boxes, right-angle yaw differences."""
    n = 300
    a = random_bev(n, gen)
    b = random_bev(n, gen)
    b[:100, 4] = a[:100, 4]                                       # parallel edges
    b[100:150, 4] = a[100:150, 4] + math.pi / 2                   # perpendicular
    grid = np.column_stack([gen.integers(-2, 3, (100, 2)) * 0.5, gen.integers(1, 5, (100, 2)) * 0.5,
                            gen.integers(0, 4, 100) * (math.pi / 2)])
    grid_b = np.column_stack([gen.integers(-2, 3, (100, 2)) * 0.5, gen.integers(1, 5, (100, 2)) * 0.5,
                              gen.integers(0, 4, 100) * (math.pi / 2)])
    a[150:250], b[150:250] = grid, grid_b                         # coincident axis-aligned edges
    b[250:275, :2] = a[250:275, :2]                               # same centre
    b[275:] = a[275:]                                             # identical
    return a, b


def t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


# ---------------------------------------------------------------- corners and helpers

def test_corners_match_rotation_oracle_and_are_counter_clockwise():
    gen = np.random.default_rng(0)
    b3 = random_3d(50, gen)
    bev = b3[:, [0, 1, 3, 4, 6]]
    c2 = bev_corners(t(bev)).numpy()
    assert np.abs(c2 - np_bev_corners(bev)).max() < 1e-12
    assert np.abs(bev_corners(t(b3)).numpy() - c2).max() == 0          # [.., 7] accepted
    x, y = c2[..., 0], c2[..., 1]
    signed = 0.5 * (x * np.roll(y, -1, 1) - np.roll(x, -1, 1) * y).sum(1)
    assert np.allclose(signed, bev[:, 2] * bev[:, 3])                 # positive: counter-clockwise
    c3 = box_corners(t(b3)).numpy()
    assert c3.shape == (50, 8, 3)
    assert np.allclose(c3[:, :4, :2], c2) and np.allclose(c3[:, 4:, :2], c2)
    assert np.allclose(c3[:, :4, 2], (b3[:, 2] - b3[:, 5] / 2)[:, None])
    assert np.allclose(c3[:, 4:, 2], (b3[:, 2] + b3[:, 5] / 2)[:, None])
    assert np.allclose(c3.mean(1), b3[:, :3])                          # (x, y, z) is the centre
    # heading: corners 0, 1 are the front (+l/2 along yaw)
    one = box_corners(torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]]))[0]
    assert torch.allclose(one[0, :2], torch.tensor([1.0, 2.0]), atol=1e-6)
    assert torch.allclose(one[1, :2], torch.tensor([-1.0, 2.0]), atol=1e-6)


def test_limit_period_and_enlarge():
    a = torch.tensor([-7.0, -math.pi, 0.0, math.pi, 4.0, 10.0], dtype=torch.float64)
    w = limit_period(a)
    assert ((w >= -math.pi) & (w < math.pi)).all()
    assert torch.allclose(torch.cos(w), torch.cos(a)) and torch.allclose(torch.sin(w), torch.sin(a))
    z = limit_period(a, offset=0.0)
    assert ((z >= 0) & (z < 2 * math.pi)).all()
    assert limit_period(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    boxes = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.3]])
    big = enlarge_boxes(boxes, 0.5)
    assert torch.allclose(big, torch.tensor([[1.0, 2.0, 3.0, 4.5, 2.5, 1.5, 0.3]]))
    per_dim = enlarge_boxes(boxes, torch.tensor([1.0, 0.0, -2.0]))
    assert torch.allclose(per_dim[0, 3:6], torch.tensor([5.0, 2.0, 0.0]))     # floored at 0
    assert torch.allclose(enlarge_boxes(boxes[:, [0, 1, 3, 4, 6]], 1.0)[0, 2:4], torch.tensor([5.0, 3.0]))
    # a point just outside the box is inside the enlarged box
    p = torch.tensor([[1.0 + 2.1 * math.cos(0.3), 2.0 + 2.1 * math.sin(0.3), 3.0]])
    assert not points_in_boxes(p, boxes)[0, 0] and points_in_boxes(p, big)[0, 0]


# ---------------------------------------------------------------- BEV IoU

def test_bev_iou_matches_shapely_on_random_and_degenerate_pairs():
    gen = np.random.default_rng(1)
    a, b = random_bev(2000, gen), random_bev(2000, gen)
    ha, hb = hard_pairs(gen)
    a, b = np.concatenate([a, ha]), np.concatenate([b, hb])
    got = bev_iou_aligned(t(a), t(b)).numpy()
    ref = np.array([shapely_iou(x, y) for x, y in zip(a, b)])
    assert (ref > 0.1).sum() > 500                                    # many real overlaps
    assert np.abs(got - ref).max() < 1e-6
    assert np.allclose(got[-25:], 1.0, atol=1e-12)                    # identical boxes


def test_bev_iou_matrix_matches_shapely_and_aligned_diagonal():
    gen = np.random.default_rng(2)
    a, b = random_bev(60, gen, spread=3.0), random_bev(45, gen, spread=3.0)
    full = bev_iou(t(a), t(b)).numpy()
    ref = np.array([[shapely_iou(x, y) for y in b] for x in a])
    assert full.shape == (60, 45)
    assert np.abs(full - ref).max() < 1e-6
    sq = bev_iou(t(a[:45]), t(b))
    assert torch.allclose(sq.diagonal(), bev_iou_aligned(t(a[:45]), t(b)), atol=1e-12)
    # chunking does not change the result
    assert np.abs(bev_iou(t(a), t(b), max_pairs=7).numpy() - full).max() < 1e-12


def test_bev_iou_hand_cases():
    unit = [0.0, 0.0, 1.0, 1.0, 0.0]
    cases = [
        (unit, unit, 1.0),                                             # identical
        (unit, [0.5, 0.0, 1.0, 1.0, 0.0], 1 / 3),                     # offset by half: 0.5 / 1.5
        (unit, [0.0, 0.0, 1.0, 1.0, math.pi / 4], 1 / math.sqrt(2)),  # octagon 2*sqrt2-2
        (unit, [3.0, 0.0, 1.0, 1.0, 0.3], 0.0),                       # disjoint
        (unit, [1.0, 0.0, 1.0, 1.0, 0.0], 0.0),                       # touching along an edge
        (unit, [1.0, 1.0, 1.0, 1.0, 0.0], 0.0),                       # touching at a corner
        ([0.0, 0.0, 4.0, 2.0, 0.7], [0.1, -0.2, 1.0, 0.5, 1.9], 0.5 / 8),   # contained
        (unit, [0.0, 0.0, 1.0, 1.0, math.pi], 1.0),                   # yaw by pi: same rectangle
        (unit, [0.0, 0.0, 1.0, 1.0, math.pi / 2], 1.0),
        ([0.0, 0.0, 2.0, 1.0, 0.0], [0.0, 0.0, 2.0, 1.0, math.pi / 2], 1 / 3),  # cross: 1 / 3
        (unit, [0.0, 0.0, 0.0, 0.0, 0.0], 0.0),                       # zero-size
        ([0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], 0.0),
        (unit, [0.0, 0.0, 2.0, 0.0, 0.3], 0.0),                       # degenerate segment
    ]
    a = t([c[0] for c in cases])
    b = t([c[1] for c in cases])
    got = bev_iou_aligned(a, b)
    assert torch.isfinite(got).all()
    assert torch.allclose(got, t([c[2] for c in cases]), atol=1e-12), got
    assert torch.allclose(bev_iou(a, b).diagonal(), got, atol=1e-12)
    # far from the origin: no loss of precision
    far = a.clone()
    far[:, :2] += 1e5
    farb = b.clone()
    farb[:, :2] += 1e5
    assert torch.allclose(bev_iou_aligned(far, farb), got, atol=1e-9)


def test_bev_iou_shapes_dtypes_and_errors():
    gen = np.random.default_rng(3)
    a32 = t(random_3d(10, gen)).float()
    assert bev_iou(a32, a32).dtype == torch.float32
    assert bev_iou(a32, a32.double()).dtype == torch.float64
    assert torch.allclose(bev_iou(a32, a32[:, [0, 1, 3, 4, 6]]), bev_iou(a32, a32))   # 7 == 5 columns
    assert bev_iou(a32[:0], a32).shape == (0, 10)
    assert bev_iou(a32, a32[:0]).shape == (10, 0)
    assert bev_iou_aligned(a32[:0], a32[:0]).shape == (0,)
    bad = a32.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        bev_iou(bad, a32)
    neg = a32.clone()
    neg[0, 3] = -1
    with pytest.raises(ValueError, match="negative"):
        bev_iou(neg, a32)
    with pytest.raises(ValueError, match="shape"):
        bev_iou(a32[:, :4], a32)
    with pytest.raises(ValueError, match="rows"):
        bev_iou_aligned(a32[:3], a32[:4])


# ---------------------------------------------------------------- 3D IoU

def test_iou_3d_matches_shapely_times_height_overlap():
    gen = np.random.default_rng(4)
    a, b = random_3d(40, gen), random_3d(30, gen)
    got = iou_3d(t(a), t(b)).numpy()
    ref = np.zeros((40, 30))
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            inter, _ = shapely_inter_union(x[[0, 1, 3, 4, 6]], y[[0, 1, 3, 4, 6]])
            dz = max(0.0, min(x[2] + x[5] / 2, y[2] + y[5] / 2) - max(x[2] - x[5] / 2, y[2] - y[5] / 2))
            vol = inter * dz
            ref[i, j] = vol / (np.prod(x[3:6]) + np.prod(y[3:6]) - vol)
    assert (ref > 0.05).sum() > 50
    assert np.abs(got - ref).max() < 1e-6
    sq = iou_3d(t(a[:30]), t(b))
    assert torch.allclose(sq.diagonal(), iou_3d_aligned(t(a[:30]), t(b)), atol=1e-12)


def test_iou_3d_hand_cases():
    cube = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    a = t([cube, cube, cube, cube, [0, 0, 0, 2, 2, 2, 0.4]])
    b = t([cube, [0, 0, 0.5, 1, 1, 1, 0], [0, 0, 1.0, 1, 1, 1, 0], [0, 0, 0, 0, 1, 1, 0],
           [0.2, 0.1, -0.3, 1, 1, 1, 1.0]])
    want = t([1.0, 1 / 3, 0.0, 0.0, 1 / 8])                          # ..., stacked touching, flat, inside
    assert torch.allclose(iou_3d_aligned(a, b), want, atol=1e-12)
    assert torch.allclose(iou_3d(a, b).diagonal(), want, atol=1e-12)


# ---------------------------------------------------------------- points in boxes

def np_points_in_boxes(points: np.ndarray, boxes: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    out = np.zeros((len(points), len(boxes)), dtype=bool)
    for j, (x, y, z, l, w, h, r) in enumerate(boxes):
        rot = np.array([[math.cos(r), math.sin(r)], [-math.sin(r), math.cos(r)]])   # world -> box
        local = (points[:, :2] - [x, y]) @ rot.T
        out[:, j] = ((np.abs(local[:, 0]) <= l / 2 + eps) & (np.abs(local[:, 1]) <= w / 2 + eps)
                     & (np.abs(points[:, 2] - z) <= h / 2 + eps))
    return out


def test_points_in_boxes_matches_frame_transform_oracle():
    gen = np.random.default_rng(5)
    boxes = random_3d(12, gen)
    pts = gen.uniform(-4, 4, (3000, 3))
    pts[:, 2] = gen.uniform(-2, 2, 3000)
    corners = box_corners(t(boxes)).numpy().reshape(-1, 3)        # on the boundary: inside
    pts = np.concatenate([pts, corners])
    got = points_in_boxes(t(pts), t(boxes)).numpy()
    ref = np_points_in_boxes(pts, boxes)
    assert ref[:3000].any(1).sum() > 200
    assert (got == ref).all()
    assert got[3000:].reshape(12, 8, 12)[np.arange(12), :, np.arange(12)].all()
    # chunked == whole; float32 points; extra columns ignored
    assert (points_in_boxes(t(pts), t(boxes), max_block=50).numpy() == ref).all()
    with_intensity = np.column_stack([pts, gen.uniform(size=len(pts))])
    as32 = np.float32(pts).astype(np.float64), np.float32(boxes).astype(np.float64)
    assert (points_in_boxes(t(with_intensity).float(), t(boxes).float()).numpy()
            == np_points_in_boxes(*as32)).all()
    # first containing box or -1
    idx = points_in_boxes_index(t(pts), t(boxes), max_block=50).numpy()
    want = np.where(ref.any(1), ref.argmax(1), -1)
    assert (idx == want).all() and (want == -1).any() and (ref.sum(1) > 1).any()


def test_points_in_boxes_boundary_and_empty():
    box = torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.0]])
    pts = torch.tensor([[3.0, 2.0, 3.0], [3.0 + 1e-6, 2.0, 3.0], [3.001, 2.0, 3.0],
                        [1.0, 3.0, 3.5], [1.0, 2.0, 3.5 + 1e-3]])
    assert points_in_boxes(pts, box)[:, 0].tolist() == [True, True, False, True, False]
    assert points_in_boxes(pts, box[:0]).shape == (5, 0)
    assert points_in_boxes(pts[:0], box).shape == (0, 1)
    assert points_in_boxes_index(pts, box[:0]).tolist() == [-1] * 5
    assert points_in_boxes_index(pts[:0], box).shape == (0,)
    with pytest.raises(ValueError, match="points"):
        points_in_boxes(pts[:, :2], box)
    with pytest.raises(ValueError, match="shape"):
        points_in_boxes(pts, box[:, :5])


# ---------------------------------------------------------------- NMS

def loop_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep: list[int] = []
    for i in order:
        if all(shapely_iou(boxes[i], boxes[k]) <= thr for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("thr,block", [(0.1, 512), (0.3, 512), (0.7, 512), (0.1, 16), (0.7, 7)])
def test_nms_rotated_matches_loop_oracle(thr, block, monkeypatch):
    import pointenet.ops.boxes as boxes_mod

    monkeypatch.setattr(boxes_mod, "_NMS_BLOCK", block)               # one block, or many
    gen = np.random.default_rng(6)
    centres = gen.uniform(-8, 8, (12, 2))
    boxes = random_bev(200, gen)
    boxes[:, :2] = centres[gen.integers(0, 12, 200)] + gen.normal(0, 0.4, (200, 2))
    scores = gen.integers(0, 40, 200).astype(np.float64)              # many ties
    keep = nms_rotated(t(boxes), t(scores), thr)
    assert keep.dtype == torch.long
    assert keep.tolist() == loop_nms(boxes, scores, thr)
    assert nms_rotated(t(boxes), t(scores), thr, max_out=5).tolist() == keep[:5].tolist()
    assert nms_rotated(t(boxes), t(scores), thr, max_out=len(keep) - 1).tolist() == keep[:-1].tolist()
    seven = np.column_stack([boxes[:, :2], np.zeros(200), boxes[:, 2:4], np.ones(200), boxes[:, 4]])
    assert nms_rotated(t(seven).float(), t(scores).float(), thr, max_pairs=100).tolist() == keep.tolist()


def test_nms_rotated_edge_cases():
    b = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0, 0.0], [5.0, 0.0, 1.0, 1.0, 0.0]])
    s = torch.tensor([0.5, 0.5, 0.1])
    assert nms_rotated(b, s, 0.5).tolist() == [0, 2]                 # tie: lower index first
    assert nms_rotated(b, s, 1.0).tolist() == [0, 1, 2]              # IoU 1 is not > 1
    assert nms_rotated(b, s, -0.1).tolist() == [0]
    assert nms_rotated(b, s, 0.5, max_out=0).tolist() == []
    assert nms_rotated(b[:0], s[:0], 0.5).shape == (0,)
    with pytest.raises(ValueError, match="scores"):
        nms_rotated(b, s[:2], 0.5)


# ---------------------------------------------------------------- coders

@pytest.mark.parametrize("sincos", [False, True])
def test_residual_coder_round_trip(sincos):
    gen = np.random.default_rng(7)
    boxes, anchors = t(random_3d(100, gen, spread=20.0)), t(random_3d(100, gen, spread=20.0))
    coder = ResidualCoder(encode_angle_by_sincos=sincos)
    codes = coder.encode(boxes, anchors)
    assert codes.shape == (100, coder.code_size) == (100, 8 if sincos else 7)
    back = coder.decode(codes, anchors)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-10)
    assert torch.allclose(limit_period(back[:, 6] - boxes[:, 6]), torch.zeros(100, dtype=torch.float64),
                          atol=1e-10)
    # identity code for a box equal to its anchor; broadcast one anchor over many boxes
    assert torch.allclose(coder.encode(anchors, anchors)[:, :6], torch.zeros(100, 6, dtype=torch.float64))
    one = anchors[:1]
    assert torch.allclose(coder.decode(coder.encode(boxes, one), one)[:, :6], boxes[:, :6], atol=1e-10)
    # point-based reference boxes
    ref = ResidualCoder.anchors_from_points(boxes[:, :3] + 0.3, torch.tensor([3.9, 1.6, 1.56]))
    assert torch.allclose(coder.decode(coder.encode(boxes, ref), ref)[:, :6], boxes[:, :6], atol=1e-10)
    with pytest.raises(ValueError, match="positive"):
        coder.encode(boxes, torch.zeros(100, 7, dtype=torch.float64))


@pytest.mark.parametrize("sincos", [False, True])
def test_residual_coder_symmetric_heading_codes_the_yaw_modulo_pi(sincos):
    gen = np.random.default_rng(8)
    boxes, anchors = t(random_3d(100, gen, spread=20.0)), t(random_3d(100, gen, spread=20.0))
    coder = ResidualCoder(encode_angle_by_sincos=sincos, symmetric_heading=True)
    codes = coder.encode(boxes, anchors)
    turned = torch.cat([boxes[:, :6], boxes[:, 6:] + math.pi], 1)
    assert torch.allclose(coder.encode(turned, anchors), codes, atol=1e-10)   # a box and its half turn: one code
    back = coder.decode(codes, anchors)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-10)
    assert torch.allclose(limit_period(back[:, 6] - boxes[:, 6], 0.5, math.pi), torch.zeros(100, dtype=torch.float64),
                          atol=1e-10)
    assert ((back[:, 6] - anchors[:, 6]).abs() <= math.pi / 2 + 1e-10).all()  # the yaw nearest the anchor's
    # hand values against a yaw-0 anchor: yaw 3 pi / 4 is the axis at -pi / 4
    anchor = t(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]))
    box = t(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.75 * math.pi]]))
    want = [math.cos(1.5 * math.pi) - 1.0, math.sin(1.5 * math.pi)] if sincos else [-0.25 * math.pi]
    code = coder.encode(box, anchor)
    assert torch.allclose(code[0, 6:], t(np.array(want)), atol=1e-12)
    assert math.isclose(float(coder.decode(code, anchor)[0, 6]), -0.25 * math.pi, abs_tol=1e-12)


def perfect_prediction(coder: BinBasedCoder, targets: dict, gen: torch.Generator) -> torch.Tensor:
    n = targets["x_bin"].shape[0]
    K, H = coder.num_loc_bin, coder.num_heading_bin
    pred = torch.randn(n, coder.code_size, generator=gen, dtype=torch.float64) * 0.1
    rows = torch.arange(n)
    layout = (("x_bin", "x_res", 0, 2 * K, K), ("y_bin", "y_res", K, 3 * K, K),
              ("heading_bin", "heading_res", 4 * K + 1, 4 * K + 1 + H, H))
    for bin_key, res_key, off_bin, off_res, width in layout:
        pred[:, off_bin:off_bin + width] = -10.0
        pred[rows, off_bin + targets[bin_key]] = 10.0
        pred[rows, off_res + targets[bin_key]] = targets[res_key].double()
    pred[:, 4 * K] = targets["z_res"].double()
    pred[:, -3:] = targets["size_res"].double()
    return pred


def test_bin_based_coder_perfect_prediction_round_trip_and_loss():
    gen = np.random.default_rng(8)
    coder = BinBasedCoder(loc_scope=3.0, loc_bin_size=0.5, num_heading_bin=12)
    assert coder.num_loc_bin == 12 and coder.code_size == 4 * 12 + 1 + 24 + 3
    n = 400
    boxes = random_3d(n, gen, spread=10.0)
    boxes[:, 6] = gen.uniform(-3 * math.pi, 3 * math.pi, n)
    points = boxes[:, :3] + gen.uniform(-2.99, 2.99, (n, 3))          # centres within the scope
    points[:5, :2] = boxes[:5, :2] + [[3.0, -3.0], [-3.0, 3.0], [0.5, 0.0], [0, 0], [-2.5, 1.0]]  # edges
    boxes[:5, 6] = [0.0, math.pi / 12, -math.pi / 12, math.pi, 2 * math.pi - 1e-9]   # bin borders
    mean = torch.tensor([3.9, 1.6, 1.56], dtype=torch.float64)
    tgt = coder.encode(t(points), t(boxes), mean)
    for k in ("x_bin", "y_bin", "heading_bin"):
        assert tgt[k].dtype == torch.long
    assert tgt["x_bin"].min() >= 0 and tgt["x_bin"].max() < 12 and tgt["heading_bin"].max() < 12
    assert tgt["x_res"].abs().max() <= 0.5 + 1e-9 and tgt["heading_res"].abs().max() <= 1 + 1e-9
    g = torch.Generator().manual_seed(0)
    pred = perfect_prediction(coder, tgt, g)
    out = coder.decode(t(points), pred, mean)
    assert torch.allclose(out[:, :6], t(boxes[:, :6]), atol=1e-9)
    assert torch.allclose(limit_period(out[:, 6] - t(boxes[:, 6])), torch.zeros(n, dtype=torch.float64),
                          atol=1e-9)
    assert ((out[:, 6] >= -math.pi) & (out[:, 6] < math.pi)).all()
    # per-point mean sizes give the same boxes
    out2 = coder.decode(t(points), pred, mean.expand(n, 3))
    assert torch.allclose(out, out2)
    # loss: small and finite for the perfect prediction, larger for noise, gradients flow
    good = coder.loss(pred, tgt)
    noisy = torch.randn(n, coder.code_size, generator=g, dtype=torch.float64, requires_grad=True)
    bad = coder.loss(noisy, tgt)
    assert set(good) == {"loc", "angle", "size", "loss"}
    assert good["loss"] < 1e-3 and bad["loss"] > 1.0
    bad["loss"].backward()
    assert torch.isfinite(noisy.grad).all() and noisy.grad.abs().sum() > 0
    # weights: zero weights give zero loss, none of the points -> 0, not NaN
    assert coder.loss(noisy, tgt, weights=torch.zeros(n))["loss"] == 0
    empty = coder.encode(t(points[:0]), t(boxes[:0]), mean)
    assert coder.loss(noisy[:0], empty)["loss"] == 0


def test_bin_based_coder_clamps_out_of_scope_and_validates():
    coder = BinBasedCoder(loc_scope=1.0, loc_bin_size=0.5, num_heading_bin=4)
    boxes = torch.tensor([[5.0, -5.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    tgt = coder.encode(torch.zeros(1, 3), boxes, [4.0, 2.0, 1.5])
    assert tgt["x_bin"].item() == 3 and tgt["y_bin"].item() == 0
    pred = perfect_prediction(coder, tgt, torch.Generator().manual_seed(0)).float()
    out = coder.decode(torch.zeros(1, 3), pred, [4.0, 2.0, 1.5])
    assert torch.allclose(out[0, :2], torch.tensor([1.0, -1.0]))            # clamped to the scope
    with pytest.raises(ValueError, match="multiple"):
        BinBasedCoder(loc_scope=1.0, loc_bin_size=0.3)
    with pytest.raises(ValueError, match="prediction"):
        coder.decode(torch.zeros(1, 3), torch.zeros(1, 5), [4.0, 2.0, 1.5])
    with pytest.raises(ValueError, match="mean_size"):
        coder.encode(torch.zeros(1, 3), boxes, [4.0, 2.0])


# ---------------------------------------------------------------- CUDA

@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu():
    gen = np.random.default_rng(9)
    a, b = t(random_3d(300, gen)), t(random_3d(200, gen))
    pts = t(gen.uniform(-3, 3, (5000, 3)))
    dev = torch.device("cuda")
    assert torch.allclose(bev_iou(a.to(dev), b.to(dev)).cpu(), bev_iou(a, b), atol=1e-12)
    assert torch.allclose(iou_3d(a.float().to(dev), b.float().to(dev)).cpu(), iou_3d(a.float(), b.float()),
                          atol=1e-6)
    assert torch.equal(points_in_boxes(pts.to(dev), b.to(dev)).cpu(), points_in_boxes(pts, b))
    assert torch.equal(points_in_boxes_index(pts.to(dev), b.to(dev)).cpu(), points_in_boxes_index(pts, b))
    scores = t(gen.uniform(size=300))
    keep = nms_rotated(a.to(dev), scores.to(dev), 0.3)
    assert keep.device.type == "cuda" and keep.cpu().tolist() == nms_rotated(a, scores, 0.3).tolist()
