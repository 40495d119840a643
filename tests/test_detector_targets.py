"""Detector training targets and options against independent oracles: ground-truth jitter in the
box's own frame, the stage-1 smooth-L1 gradient against its analytic form, point sampling without
a density cliff, refinement heads without batch norm, and the residual box coder of stage 1."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from pointenet.data.scenes import SimulatedScenes, sample_points
from pointenet.data.spec import build_dataset
from pointenet.models import create_model
from pointenet.models.detector import BinBasedCoder, ResidualCoder, canonical_transform
from pointenet.models.detector.losses import rpn_loss
from pointenet.models.detector.targets import jitter_boxes
from pointenet.tasks import detection as T
from test_detector import TINY

def tiny(**kw):
    torch.manual_seed(0)
    cfg = {**TINY, **kw}
    cfg["rpn"] = {**TINY["rpn"], **kw.get("rpn", {})}
    cfg["rcnn"] = {**TINY["rcnn"], **kw.get("rcnn", {})}
    return create_model("pointrcnn", **cfg)


def angle_gap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Absolute angle differences, wrapped into [0, pi]."""
    return torch.atan2(torch.sin(a - b), torch.cos(a - b)).abs()


# ------------------------------------------------------------------------------- 1. gt jitter


def test_gt_jitter_is_in_the_box_frame():
    # a 4 m x 1 m box turned by 90 degrees: its length lies along LiDAR y
    box = torch.tensor([[10.0, 5.0, -1.0, 4.0, 1.0, 1.5, math.pi / 2]], dtype=torch.float64)
    torch.manual_seed(0)
    j = jitter_boxes(box, 4000)
    std = (j[:, :3] - box[:, :3]).std(0)
    # oracle: 0.1 of the length along the heading (LiDAR y), of the width across it (LiDAR x)
    assert abs(std[0] / 0.1 - 1) < 0.1 and abs(std[1] / 0.4 - 1) < 0.1 and abs(std[2] / 0.15 - 1) < 0.1
    # exact oracle at random yaws: the same noise draw, read back in each box's canonical frame
    g = torch.Generator().manual_seed(1)
    boxes = torch.cat([torch.rand(5, 3, generator=g) * 20, torch.rand(5, 3, generator=g) * 3 + 0.5,
                       (torch.rand(5, 1, generator=g) * 2 - 1) * math.pi], 1).double()
    torch.manual_seed(2)
    j = jitter_boxes(boxes, 3)
    torch.manual_seed(2)
    noise = torch.randn(15, 7, dtype=torch.float64)
    b = boxes.repeat(3, 1)
    local = canonical_transform(j[:, None, :3], b)[:, 0]
    assert torch.allclose(local, noise[:, :3] * 0.1 * b[:, 3:6], atol=1e-10)
    assert torch.allclose(j[:, 3:6], b[:, 3:6] * torch.exp(0.05 * noise[:, 3:6]), atol=1e-10)
    assert torch.allclose(j[:, 6], b[:, 6] + 0.1 * noise[:, 6], atol=1e-10)


# ------------------------------------------------------------------------------- 2. smooth-L1 beta


def smooth_l1_grad(d: torch.Tensor, beta: float) -> torch.Tensor:
    """d/dx of smooth-L1(x - t) at residual d = x - t: d / beta inside |d| < beta, sign(d) outside."""
    return torch.where(d.abs() < beta, d / beta, torch.sign(d))


def _stage1_case(coder, mean_sizes):
    """Two frames, 6 foreground points in 2 boxes and 4 background points; targets and predictions
    that differ by known residuals. Returns the rpn_loss inputs and the residuals ``[F, code]``."""
    gt = [torch.tensor([[10.0, 2.0, -0.9, 3.9, 1.6, 1.5, 0.4]], dtype=torch.float64),
          torch.tensor([[20.0, -3.0, -0.8, 0.8, 0.6, 1.7, -2.9]], dtype=torch.float64)]
    pts = torch.zeros(2, 5, 3, dtype=torch.float64)
    pts[0, :3] = torch.tensor([[10.5, 2.1, -1.0], [9.6, 1.8, -0.6], [11.0, 2.3, -1.2]])
    pts[1, :3] = torch.tensor([[20.1, -3.1, -0.5], [19.9, -2.9, -1.1], [20.2, -3.0, -0.2]])
    pts[:, 3:] = torch.tensor([[40.0, 10.0, 0.0], [45.0, -10.0, 0.0]])
    fg = torch.tensor([[1, 1, 1, 0, 0]] * 2)
    pcls = torch.tensor([[0, 0, 0, -1, -1], [1, 1, 1, -1, -1]])
    pbox = torch.tensor([[0, 0, 0, -1, -1]] * 2)
    fpts = pts[:, :3].reshape(-1, 3)
    boxes = torch.cat([gt[0].expand(3, 7), gt[1].expand(3, 7)])
    sizes = mean_sizes.double()[pcls[:, :3].reshape(-1)]
    g = torch.Generator().manual_seed(3)
    if isinstance(coder, BinBasedCoder):
        t = coder.encode(fpts, boxes, sizes)
        reg = torch.randn(6, coder.code_size, generator=g, dtype=torch.float64)
        for key in ("x_bin", "y_bin", "heading_bin"):          # the target bins win by far
            reg[torch.arange(6), coder._slices()[key].start + t[key]] = 20.0
        sl = coder._slices()
        z, size = sl["z_res"].start, sl["size_res"]
        d = torch.tensor([0.03, -0.05, 0.08, 0.5, -0.02, 0.01], dtype=torch.float64)
        reg[:, z] = t["z_res"] + d
        ds = d[:, None] * torch.tensor([1.0, -0.5, 0.25], dtype=torch.float64)
        reg[:, size] = t["size_res"] + ds
        resid = {z: d, **{size.start + k: ds[:, k] for k in range(3)}}
    else:
        t = coder.encode(boxes, coder.anchors_from_points(fpts, sizes))
        d = (torch.rand(6, coder.code_size, generator=g, dtype=torch.float64) - 0.5) * 0.2
        d[0, 0] = 0.7                                             # one outside beta
        reg = t + d
        resid = {k: d[:, k] for k in range(coder.code_size)}
    full = torch.zeros(2, 5, coder.code_size, dtype=torch.float64)
    full[:, :3] = reg.reshape(2, 3, -1)
    full.requires_grad_(True)
    cls = torch.zeros(2, 5, len(mean_sizes), dtype=torch.float64)
    return (pts, cls, full, fg, pcls, pbox, gt), resid


@pytest.mark.parametrize("box_coder", ["bin", "residual"])
@pytest.mark.parametrize("beta", [1.0, 1.0 / 9.0])
def test_stage1_smooth_l1_gradient_matches_analytic(box_coder, beta):
    model = tiny(box_coder=box_coder, rpn=dict(beta=beta, reg_weight=2.0))
    assert model.rpn_cfg["beta"] == beta
    (pts, cls, reg, fg, pcls, pbox, gt), resid = _stage1_case(model.coder, model.mean_sizes)
    out = rpn_loss(model.coder, model.mean_sizes, model.rpn_cfg, pts, cls, reg, fg, pcls, pbox, gt)
    out["rpn_reg"].backward()
    grad = reg.grad[:, :3].reshape(6, -1)
    n = 6                                                         # foreground points: the loss is a mean
    for col, d in resid.items():
        w = model.rpn_cfg["size_weight"] if box_coder == "bin" and col >= model.coder._slices()["size_res"].start \
            else 1.0
        expected = 2.0 * w * smooth_l1_grad(d, beta) / n
        assert torch.allclose(grad[:, col], expected, rtol=1e-6, atol=1e-9), (col, grad[:, col], expected)
    assert (reg.grad[:, 3:] == 0).all()                           # background points get no box gradient


def test_stage1_beta_defaults_to_one():
    assert tiny().rpn_cfg["beta"] == 1.0


# ------------------------------------------------------------------------------- 3. point sampling


def _synthetic_frame(n: int = 20000, seed: int = 0) -> np.ndarray:
    """``[n, 4]`` points with planar range 2-70 m, density falling like a LiDAR's (1 / range^1.5)."""
    rng = np.random.default_rng(seed)
    u = rng.random(n)
    r = (2.0 ** -0.5 - u * (2.0 ** -0.5 - 70.0 ** -0.5)) ** -2.0     # inverse CDF of p(r) ~ r^-1.5
    phi = rng.uniform(-0.7, 0.7, n)
    return np.stack([r * np.cos(phi), r * np.sin(phi), rng.normal(-1.5, 0.3, n), rng.random(n)], 1).astype(
        np.float32)


def _band_fractions(pts: np.ndarray, rule: str, num: int, draws: int) -> np.ndarray:
    """Mean share of each 10 m band's points kept over ``draws`` seeded draws (bands 0-10 ... 60-70)."""
    band = np.minimum(np.hypot(pts[:, 0], pts[:, 1]) // 10, 6).astype(int)
    total = np.bincount(band, minlength=7)
    kept = np.zeros(7)
    for s in range(draws):
        idx = sample_points(pts, num, np.random.default_rng(s), rule=rule)
        assert len(idx) == num and len(np.unique(idx)) == num
        kept += np.bincount(band[idx], minlength=7)
    return kept / draws / total


@pytest.mark.parametrize("rule", ["random", "stratified"])
def test_sampling_keeps_the_same_share_of_every_range_band(rule):
    pts = _synthetic_frame()
    num = 4096
    frac = _band_fractions(pts, rule, num, draws=10)
    overall = num / len(pts)
    # oracle: every band keeps the global share (random: in expectation; stratified: to one point)
    assert np.all(np.abs(frac / overall - 1) < 0.1), frac / overall
    # PointRCNN's rule keeps every far point: a cliff at 40 m that the same check catches
    far = _band_fractions(pts, "far", num, draws=2)
    assert far[4] > 3 * overall and far[3] < overall


def test_stratified_sampling_is_exact_per_band():
    pts = _synthetic_frame(5000, seed=1)
    band = (np.hypot(pts[:, 0], pts[:, 1]) // 10).astype(int)
    idx = sample_points(pts, 1000, np.random.default_rng(0), rule="stratified")
    quota = np.bincount(band) * 1000 / len(pts)
    assert np.all(np.abs(np.bincount(band[idx], minlength=len(quota)) - quota) < 1)


def test_range_weighted_sampling_draws_in_proportion_to_squared_range():
    # one point of two kept: Efraimidis-Spirakis picks point i with probability w_i / sum(w),
    # w = max(range, 5 m) ** 2: 400 / (100 + 400) = 0.8 for 20 m against 10 m; 1 m weighs as 5 m
    rng = np.random.default_rng(0)
    for ranges, p_second in (((10.0, 20.0), 0.8), ((1.0, 5.0), 0.5), ((30.0, 10.0), 0.1)):
        pts = np.array([[r, 0.0, 0.0] for r in ranges], np.float32)
        picks = np.array([sample_points(pts, 1, rng, rule="range_weighted")[0] for _ in range(4000)])
        assert abs(picks.mean() - p_second) < 0.03, (ranges, picks.mean())


def test_range_weighted_sampling_keeps_a_larger_share_of_far_points():
    pts = _synthetic_frame(5000, seed=1)
    rng_xy = np.hypot(pts[:, 0], pts[:, 1])
    idx = sample_points(pts, 1000, np.random.default_rng(0), rule="range_weighted")
    assert len(np.unique(idx)) == 1000
    near, far = rng_xy < np.quantile(rng_xy, 0.25), rng_xy > np.quantile(rng_xy, 0.75)
    kept = np.zeros(len(pts), bool)
    kept[idx] = True
    assert kept[far].mean() > 2 * kept[near].mean()          # uniform sampling: equal shares


def test_sampling_option_reaches_the_scene_sets():
    assert build_dataset("simulated", "train", 1024, sampling="random").sampling == "random"
    assert SimulatedScenes("val", 1, 1024).sampling == "far"
    with pytest.raises(ValueError, match="sampling"):
        SimulatedScenes("val", 1, 1024, sampling="nearest")


# ------------------------------------------------------------------------------- 4. head norm


def test_refinement_heads_without_batch_norm_score_each_roi_alone():
    with_bn, without = tiny().refine, tiny(head_norm="none").refine
    assert any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in with_bn.modules())
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in without.modules())
    g = torch.Generator().manual_seed(4)
    x = torch.randn(6, 32, 6 + with_bn.feat_dim, generator=g)
    x[1:] = x[1:] * 3 + 1                                         # the other RoIs differ in distribution
    without.train()
    cls_all, reg_all = without(x)
    cls_one, reg_one = without(x[:1])
    assert torch.allclose(cls_all[:1], cls_one, atol=1e-5) and torch.allclose(reg_all[:1], reg_one, atol=1e-5)
    with_bn.train()                                               # the check has power: batch norm fails it
    assert not torch.allclose(with_bn(x)[1][:2], with_bn(x[:2])[1], atol=1e-3)


def test_head_norm_is_checked():
    with pytest.raises(ValueError, match="norm"):
        tiny(head_norm="ln")


# ------------------------------------------------------------------------------- 5. residual coder


def _random_boxes(n: int, g: torch.Generator) -> torch.Tensor:
    yaw = (torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    yaw[:4] = torch.tensor([math.pi - 1e-4, -math.pi + 1e-4, math.pi, -math.pi], dtype=torch.float64)
    return torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) * 60 - 30,
                      torch.rand(n, 1, generator=g, dtype=torch.float64) - 1.5,
                      torch.rand(n, 3, generator=g, dtype=torch.float64) * 4 + 0.3, yaw[:, None]], 1)


def test_residual_box_coder_round_trip_and_code():
    model = tiny(box_coder="residual").double()
    assert isinstance(model.coder, ResidualCoder) and model.coder.code_size == 8
    assert model.reg_head[-1].out_features == 8
    g = torch.Generator().manual_seed(5)
    boxes = _random_boxes(40, g)
    pts = boxes[:, :3] + torch.randn(40, 3, generator=g, dtype=torch.float64) * 0.5
    labels = torch.randint(0, 3, (40,), generator=g)
    mean = model.mean_sizes[labels]
    code = model.coder.encode(boxes, model.coder.anchors_from_points(pts, mean))
    # oracle, by hand: centre offsets over the mean size's BEV diagonal, z over its height, log
    # sizes, and the heading as (cos yaw - 1, sin yaw) against the anchor's yaw 0
    diag = mean[:, :2].norm(dim=1, keepdim=True)
    hand = torch.cat([(boxes[:, :2] - pts[:, :2]) / diag, (boxes[:, 2:3] - pts[:, 2:3]) / mean[:, 2:3],
                      torch.log(boxes[:, 3:6] / mean), torch.cos(boxes[:, 6:]) - 1, torch.sin(boxes[:, 6:])], 1)
    assert torch.allclose(code, hand, atol=1e-12)
    back = model._decode(pts, code, labels)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    assert (angle_gap(back[:, 6], boxes[:, 6]) < 1e-9).all()


def test_residual_coder_and_no_norm_train_and_detect():
    frame = SimulatedScenes("train", 1, 1024, frame_seed=3)[0]
    model = tiny(box_coder="residual", head_norm="none")
    batch = T.collate([frame, frame])
    labels = [T.gt_labels(n, model.classes) for n in batch["gt_names"]]
    model.train()
    out = model(batch["points"], batch["gt_boxes"], labels)
    assert torch.isfinite(out["loss"]) and out["rpn_reg"] > 0
    out["loss"].backward()
    assert model.reg_head[-1].weight.grad.abs().sum() > 0
    model.eval()
    for d in model(batch["points"]):
        assert d["boxes"].shape == (len(d["scores"]), 7) and torch.isfinite(d["boxes"]).all()


def test_box_coder_is_checked():
    with pytest.raises(ValueError, match="box_coder"):
        tiny(box_coder="anchor")
