"""The single-stage detector (PointSSD): centre-ness against hand-computed cases, the soft focal
loss, the residual box code, per-class NMS, the classification targets (the centre-ness of each
foreground point's vote), the output contract with and without the plug-in, the presets, overfitting
one synthetic frame, and ``pointenet detect train / predict / eval`` end to end; the vote-centred
aggregation (``head.aggregate: vote``): the vote loss by hand, grouping at given centres against a
brute-force loop, the candidates and their voted centres, its output contract and overfitting."""

import json
import math

import pytest
import torch
import yaml

from pointenet.data.lidar_sim import write_simulated_kitti
from pointenet.models import create_model, load_preset
from pointenet.models.detector import (MEAN_SIZES, PointSSD, ResidualCoder, centreness, nms_per_class,
                                       point_boxes, soft_focal_loss)
from pointenet.models.detector.backbone import SetAbstraction
from pointenet.models.detector.single_stage import class_targets, corner_loss, ssd_loss, vote_loss
from pointenet.nn.dse import focal_loss
from pointenet.ops.boxes import iou_3d
from pointenet.tasks import detection as T
from conftest import run

#: A detector small enough to train in seconds on 512-point frames.
TINY = dict(
    num_points=512,
    backbone=dict(npoints=(128, 32, 16, 8), radii=((0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 8.0)),
                  nsamples=((8, 16),) * 4, mlps=(((16, 32), (16, 32)), ((32, 64), (32, 64)), ((64, 64), (64, 64)),
                                                 ((64, 64), (64, 64))), fp_mlps=((32,), (32,), (64,), (64,))),
    head=dict(head_dims=(32, 32)))
#: The slim plug-in on 512 points (k = 8 so that its coarsest stage still has 8 points to group).
PLUGIN = dict(plugin_size="slim",
              plugin_args={"mge": {"num_points": 512, "k": 8, "surface_neighbours": (8, 8, None, None)}})
SQRT3_9 = 9.0 ** (-1.0 / 3.0)                    # (1/3 * 1/3 * 1) ** (1/3)


def tiny(**kw) -> PointSSD:
    torch.manual_seed(0)
    return create_model("point-ssd", **{**TINY, **kw})


def rotate(local: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """Box-frame offsets ``[P, 3]`` -> LiDAR points of ``box [7]``."""
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    x = box[0] + c * local[:, 0] - s * local[:, 1]
    y = box[1] + s * local[:, 0] + c * local[:, 1]
    return torch.stack([x, y, box[2] + local[:, 2]], 1)


def surface_points(box: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    """``n`` points on the four side faces and the top of ``box [7]`` (what a LiDAR sees)."""
    face = torch.randint(0, 5, (n,), generator=g)
    local = (torch.rand(n, 3, generator=g) - 0.5) * box[3:6]
    for f, (axis, sign) in enumerate(((0, 1), (0, -1), (1, 1), (1, -1), (2, 1))):
        local[face == f, axis] = sign * box[3 + axis] / 2
    return rotate(local, box)


BOXES = torch.tensor([[10.0, 2.0, -0.9, 3.9, 1.6, 1.56, 0.3], [16.0, -4.0, -0.85, 4.2, 1.7, 1.6, -1.2],
                      [8.0, -3.0, -0.8, 0.8, 0.6, 1.73, 0.0], [22.0, 5.0, -0.5, 5.0, 2.0, 2.4, 1.0]])
LABELS = torch.tensor([0, 0, 1, -1])             # two cars, a pedestrian, an ignored van


def synthetic_frame(seed: int = 0, ignored: bool = True):
    """A 512-point frame: 128 points on each car, 64 on the pedestrian, 64 on the van (or more
    ground without it), the rest on the ground; ``(points [1, 512, 4], [boxes], [labels])``."""
    g = torch.Generator().manual_seed(seed)
    n = 4 if ignored else 3
    parts = [surface_points(b, k, g) for b, k in zip(BOXES[:n], (128, 128, 64, 64))]
    rest = 512 - sum(len(p) for p in parts)
    parts.append(torch.rand(rest, 3, generator=g) * torch.tensor([30.0, 20.0, 0.05]) + torch.tensor([2.0, -10.0, -1.7]))
    xyz = torch.cat(parts)
    pts = torch.cat([xyz, torch.rand(len(xyz), 1, generator=g)], 1)[None]
    return pts, [BOXES[:n].clone()], [LABELS[:n].clone()]


# ------------------------------------------------------------------------------- targets


def test_centreness_against_hand_computed_cases():
    box = torch.tensor([1.0, 2.0, 0.5, 4.0, 2.0, 2.0, 0.7], dtype=torch.float64)
    local = torch.tensor([[0.0, 0.0, 0.0],      # centre: 1
                          [2.0, 0.3, 0.1],      # on the front face: 0
                          [0.2, -1.0, 0.0],     # on a side face: 0
                          [0.1, 0.2, 1.0],      # on the top: 0
                          [1.0, 0.5, 0.0],      # (1/3 along l) * (1/3 along w) * (1 along h)
                          [-1.0, -0.5, 0.5],    # (1/3) * (1/3) * (0.5 / 1.5)
                          [2.5, 0.0, 0.0]],     # outside: 0
                         dtype=torch.float64)
    got = centreness(rotate(local, box), box.expand(len(local), 7))
    want = torch.tensor([1.0, 0.0, 0.0, 0.0, SQRT3_9, (1 / 27) ** (1 / 3), 0.0], dtype=torch.float64)
    assert torch.allclose(got, want, atol=1e-9)


def test_soft_focal_loss_is_the_focal_loss_on_hard_targets_and_hand_values_on_soft_ones():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(200, generator=g, dtype=torch.float64) * 3
    t = (torch.rand(200, generator=g) > 0.7).double()
    for alpha in (0.25, None):
        assert torch.allclose(soft_focal_loss(z, t, 2.0, alpha), focal_loss(z, t, 2.0, alpha, reduction="none"))
    z0 = torch.zeros(3, dtype=torch.float64)                    # p = 1/2, BCE = log 2 for any target
    got = soft_focal_loss(z0, torch.tensor([0.5, 0.25, 0.0], dtype=torch.float64), 2.0, 0.25)
    want = torch.tensor([0.0, math.log(2) * 0.25 ** 2 * 0.25, math.log(2) * 0.5 ** 2 * 0.75], dtype=torch.float64)
    assert torch.allclose(got, want)


def test_residual_code_round_trip_and_vote():
    g = torch.Generator().manual_seed(1)
    coder = ResidualCoder(encode_angle_by_sincos=True)
    pts = torch.rand(50, 3, generator=g, dtype=torch.float64) * 20
    mean = torch.tensor(MEAN_SIZES["Car"], dtype=torch.float64).expand(50, 3)
    boxes = torch.cat([pts + torch.randn(50, 3, generator=g, dtype=torch.float64),
                       mean * torch.exp(0.2 * torch.randn(50, 3, generator=g, dtype=torch.float64)),
                       (torch.rand(50, 1, generator=g, dtype=torch.float64) * 2 - 1) * math.pi], 1)
    code = coder.encode(boxes, coder.anchors_from_points(pts, mean))
    assert code.shape == (50, 8)
    back = point_boxes(coder, pts, code, mean)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-9)
    assert torch.allclose(torch.cos(back[:, 6] - boxes[:, 6]), torch.ones(50, dtype=torch.float64), atol=1e-9)
    # the first three entries are the vote: the offset to the centre over the BEV diagonal and height
    diag = math.hypot(*MEAN_SIZES["Car"][:2])
    vote = torch.cat([code[:, :2] * diag, code[:, 2:3] * MEAN_SIZES["Car"][2]], 1)
    assert torch.allclose(pts + vote, boxes[:, :3], atol=1e-9)


def test_axis_heading_corner_loss_takes_the_nearer_of_the_box_and_its_half_turn():
    gt = BOXES[:3].double()
    turned = torch.cat([gt[:, :6], gt[:, 6:] + math.pi], 1)
    assert corner_loss(turned, gt, symmetric=True) == 0.0
    # the full heading: each corner of the half turn lies across the box, at the BEV diagonal
    diag = torch.hypot(gt[:, 3], gt[:, 4])
    want = torch.where(diag > 1.0, diag - 0.5, 0.5 * diag ** 2).mean()       # smooth-L1, beta 1
    assert torch.allclose(corner_loss(turned, gt), want)
    shifted = torch.cat([gt[:, :1] + 0.3, gt[:, 1:]], 1)                      # a shift: both alike
    assert torch.allclose(corner_loss(shifted, gt, symmetric=True), corner_loss(shifted, gt))
    assert torch.allclose(corner_loss(shifted, gt), torch.tensor(0.5 * 0.3 ** 2, dtype=torch.float64))
    assert tiny(head=dict(TINY["head"], heading="axis")).coder.symmetric_heading
    assert not tiny().coder.symmetric_heading
    with pytest.raises(ValueError, match="heading"):
        tiny(head=dict(TINY["head"], heading="half"))


def test_classification_targets_are_the_centreness_of_each_vote():
    """Codes chosen so that point 0 votes for the car's centre (target 1 in the Car column),
    point 1 for the box-frame offset (1, 0.5, 0) of a 4 x 2 x 2 box (target 9^(-1/3)), point 2 is
    background and point 3 lies in an ignored box (its logits do not change the loss)."""
    coder = ResidualCoder(encode_angle_by_sincos=True)
    car = torch.tensor([5.0, 1.0, -0.5, 4.0, 2.0, 2.0, 0.4])
    van = torch.tensor([15.0, 1.0, -0.5, 5.0, 2.0, 2.0, 0.0])
    xyz = torch.cat([rotate(torch.tensor([[1.5, 0.9, 0.3], [-1.8, -0.2, 0.9]]), car),
                     torch.tensor([[30.0, 0.0, -1.7], [15.0, 1.0, -0.5]])])[None]
    votes = rotate(torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0]]), car)
    mean = torch.tensor(MEAN_SIZES["Car"]).expand(2, 3)
    target_boxes = torch.cat([votes, car[3:].expand(2, 4)], 1)
    reg = torch.zeros(1, 4, 8)
    reg[0, :2] = coder.encode(target_boxes, coder.anchors_from_points(xyz[0, :2], mean))
    fg, pcls, pbox = torch.tensor([[1, 1, 0, -1]]), torch.tensor([[0, 0, -1, -1]]), torch.tensor([[0, 0, -1, -1]])
    cfg = dict(focal_gamma=2.0, focal_alpha=0.25, beta=1.0 / 9.0, reg_weight=1.0, corner_weight=1.0,
               score_target="centreness")
    sizes = torch.tensor([MEAN_SIZES[c] for c in ("Car", "Pedestrian", "Cyclist")])
    logits = torch.randn(1, 4, 3, generator=torch.Generator().manual_seed(0))
    out = ssd_loss(coder, sizes, cfg, xyz, logits, reg, fg, pcls, pbox, [torch.stack([car, van])])
    assert float(out["fg_centreness"]) == pytest.approx((1 + SQRT3_9) / 2, abs=1e-5)
    # IoU-aware targets: point 0 predicts the car itself (IoU 1), point 1 the car moved by (1, 0.5, 0)
    # in its own frame (overlap 3 x 1.5 x 2 = 9 of 16 + 16 - 9: IoU 9 / 23)
    iou = ssd_loss(coder, sizes, dict(cfg, score_target="iou"), xyz, logits, reg, fg, pcls, pbox,
                   [torch.stack([car, van])])
    assert float(iou["fg_centreness"]) == pytest.approx((1 + 9 / 23) / 2, abs=1e-5)
    want_iou = torch.zeros(1, 3, 3)
    want_iou[0, 0, 0], want_iou[0, 1, 0] = 1.0, 9 / 23
    assert float(iou["ssd_cls"]) == pytest.approx(float(soft_focal_loss(logits[0, :3], want_iou[0]).sum() / 2),
                                                  rel=1e-4)
    target = torch.zeros(1, 4, 3)
    target[0, 0, 0], target[0, 1, 0] = 1.0, SQRT3_9
    assert torch.allclose(class_targets(fg, pcls, torch.tensor([1.0, SQRT3_9]), 3), target)
    want = soft_focal_loss(logits[0, :3], target[0, :3]).sum() / 2
    assert float(out["ssd_cls"]) == pytest.approx(float(want), rel=1e-5)
    logits[0, 3] += 5.0
    again = ssd_loss(coder, sizes, cfg, xyz, logits, reg, fg, pcls, pbox, [torch.stack([car, van])])
    assert float(again["ssd_cls"]) == pytest.approx(float(out["ssd_cls"]), rel=1e-6)


def test_nms_runs_within_each_class():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [0.1, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0],
                          [0.0, 0.1, 0.0, 4.0, 2.0, 1.5, 0.0], [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    scores = torch.tensor([0.9, 0.8, 0.95, 0.3])
    labels = torch.tensor([0, 0, 1, 0])
    assert nms_per_class(boxes, scores, labels, 0.1, 10).tolist() == [2, 0, 3]    # box 1: under box 0
    assert nms_per_class(boxes, scores, labels, 0.1, 2).tolist() == [2, 0]
    assert nms_per_class(boxes, scores, torch.zeros(4, dtype=torch.long), 0.1, 10).tolist() == [2, 3]
    assert nms_per_class(boxes[:0], scores[:0], labels[:0], 0.1, 10).shape == (0,)


# ------------------------------------------------------------------------------- the network


@pytest.mark.parametrize("plugin", ["none", "mge_dse"])
def test_output_contract_in_train_and_eval(plugin):
    model = tiny(plugin=plugin, **(PLUGIN if plugin != "none" else {}))
    a, b = synthetic_frame(0), synthetic_frame(1, ignored=False)
    points = torch.cat([a[0], b[0]])
    assert model.min_points() <= 512 and model.rpn_cfg["gt_margin"] == model.head_cfg["gt_margin"]
    if plugin != "none":
        assert model.feature_dim == model.backbone.out_dim + model.plugin.out_channels
    assert model.cls_head[0].linear.in_features == model.feature_dim == model.reg_head[0].linear.in_features
    model.train()
    out = model(points, a[1] + b[1], a[2] + b[2])
    assert {"loss", "ssd_cls", "ssd_reg", "ssd_corner", "plugin", "seg_correct", "seg_count"} <= set(out)
    total = out["ssd_cls"] + out["ssd_reg"] + out["ssd_corner"] + out["plugin"]
    assert out["loss"].dim() == 0 and torch.isfinite(out["loss"]) and torch.allclose(out["loss"], total)
    assert 0 < out["seg_count"] < 1024 and 0 <= out["seg_correct"] <= out["seg_count"]   # the van: ignored
    out["loss"].backward()
    assert model.cls_head[-1].weight.grad.abs().sum() > 0 and model.reg_head[-1].weight.grad.abs().sum() > 0
    if plugin != "none":
        assert float(out["plugin"].detach()) > 0 and any(p.grad is not None for p in model.plugin.dse.parameters())
    else:
        assert float(out["plugin"].detach()) == 0
    with pytest.raises(ValueError, match="gt_boxes"):
        model(points)
    model.eval()
    dets = model(points)
    assert len(dets) == 2
    for d in dets:
        k = len(d["scores"])
        assert d["boxes"].shape == (k, 7) and d["labels"].shape == (k,) and d["seg_scores"].shape == (512,)
        assert ((d["scores"] >= model.head_cfg["score_thresh"]) & (d["scores"] <= 1)).all()
        assert (d["labels"] >= 0).all() and (d["labels"] < 3).all() and k <= model.head_cfg["max_detections"]
        assert (d["scores"][1:] <= d["scores"][:-1]).all() and (d["boxes"][:, 3:6] > 0).all()
        assert (d["dse_scores"] is None) == (plugin == "none")
        if plugin != "none":
            assert d["dse_scores"].shape == (512,)
    train_inputs = model.train().example_inputs(2, training=True)
    assert torch.isfinite(model(*train_inputs)["loss"])
    assert len(model.eval()(*model.example_inputs(1))) == 1


def test_training_loss_of_the_detection_task():
    """``tasks/detection.training_loss`` (what ``pointenet detect train`` calls) runs the model."""
    model = tiny()
    pts, boxes, labels = synthetic_frame(0)
    names = [["Car", "Car", "Pedestrian", "Van"]]
    loss, ok, n = T.training_loss(model.train(), {"points": pts, "gt_boxes": boxes, "gt_names": names},
                                  {"augment": ["flip"]}, torch.Generator().manual_seed(0))
    assert loss.dim() == 0 and torch.isfinite(loss) and 0 <= ok <= n


def test_presets_change_only_the_model_of_det_sim():
    rcnn = load_preset("det-sim")
    names = {"none": "det-sim-ssd", "mge": "det-sim-ssd-mge", "mge_dse_nod": "det-sim-ssd-mge-dse-nod",
             "mge_dse": "det-sim-ssd-mge-dse"}
    models = []
    for plugin, name in names.items():
        cfg = load_preset(name)
        assert cfg["data"] == rcnn["data"] and cfg["train"] == rcnn["train"], name
        m = cfg["model"]
        assert m["name"] == "point-ssd" and m["plugin"] == plugin and m["backbone"] == rcnn["model"]["backbone"]
        models.append({k: v for k, v in m.items() if k != "plugin"})
    assert all(m == models[0] for m in models)
    torch.manual_seed(0)
    ssd, pointrcnn = create_model(preset="det-sim-ssd-mge-dse"), create_model(preset="det-sim-mge-dse")
    count = lambda mod: sum(p.numel() for p in mod.parameters())     # noqa: E731
    assert count(ssd.backbone) == count(pointrcnn.backbone) and count(ssd.plugin) == count(pointrcnn.plugin)


def test_overfits_one_synthetic_frame():
    """200 Adam steps on one frame (two cars, a pedestrian, an ignored van): the loss falls by more
    than 10x and the three best detections not on the van (which the labels ignore, so a Car box
    there is not an error) are the three objects, each with its class and a 3D IoU above 0.4 (so
    built: 0.77-0.94 at two threads; one thread's rounding gives 0.90 / 0.83 / 0.49). Not
    asserted for ``aggregate: vote``: its 24 Car candidates can all land on one car (a per-class
    top-k has no spatial spread), and whether the second car gets one depends on the thread
    count's rounding."""
    model = tiny()
    pts, boxes, labels = synthetic_frame(0)
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    losses = []
    for _ in range(200):
        out = model.train()(pts, boxes, labels)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(float(out["loss"].detach()))
    assert sum(losses[-10:]) / 10 < 0.1 * sum(losses[:3]) / 3
    det = model.eval()(pts)[0]
    on_van = iou_3d(det["boxes"], boxes[0][3:])[:, 0] > 0.1       # the ignored van: any label is free
    top = torch.nonzero(~on_van).squeeze(1)[:3]
    iou = iou_3d(det["boxes"][top], boxes[0][:3])
    same = det["labels"][top, None] == labels[0][None, :3]
    best = torch.where(same, iou, torch.zeros_like(iou)).max(0).values
    assert (best > 0.4).all(), best


# ---------------------------------------------------------------- vote-centred aggregation

VOTE = dict(aggregate="vote", candidates=24, vote_radii=(1.0, 2.0), vote_nsamples=(8, 16),
            vote_mlps=((32,), (32,)))


def tiny_vote(**kw) -> PointSSD:
    return tiny(head=dict(TINY["head"], **VOTE), **kw)


def test_vote_loss_against_hand_computed_offsets():
    """Two foreground points (errors 1.0 / 0.05 m in x, 0 elsewhere), one background and one ignored
    point whose votes are wild: smooth-L1 with beta 0.1 is ``|e| - 0.05`` above beta and
    ``e^2 / 0.2`` below, summed over xyz, mean over the two."""
    boxes = [torch.tensor([[5.0, 1.0, -0.5, 4.0, 2.0, 2.0, 0.4], [9.0, -2.0, -0.6, 0.8, 0.6, 1.7, 0.0]])]
    xyz = torch.tensor([[[4.0, 1.5, -0.2], [9.1, -2.2, -0.1], [30.0, 0.0, 0.0], [9.0, -2.0, -0.6]]])
    truth = torch.stack([boxes[0][0, :3] - xyz[0, 0], boxes[0][1, :3] - xyz[0, 1]])
    votes = torch.full((1, 4, 3), 50.0)
    votes[0, :2] = truth + torch.tensor([[1.0, 0.0, 0.0], [0.05, 0.0, 0.0]])
    fg, pbox = torch.tensor([[1, 1, 0, -1]]), torch.tensor([[0, 1, -1, 1]])
    want = ((1.0 - 0.05) + 0.05 ** 2 / 0.2) / 2
    assert float(vote_loss(votes, xyz, fg, pbox, boxes, 0.1)) == pytest.approx(want, rel=1e-5)
    assert float(vote_loss(votes, xyz, torch.zeros_like(fg), pbox, boxes, 0.1)) == 0.0


def _nearest_picks(d: torch.Tensor, r: float, k: int) -> torch.Tensor:
    """Ball query by hand: the ``k`` nearest of distances ``d [N]``, those beyond ``r`` -> the nearest."""
    order = torch.argsort(d)
    nbr = order[:k].clone()
    nbr[d[nbr] > r] = order[0]
    return nbr


def _spread_picks(pool: int):
    """Spread ball query by hand: of the ``pool`` nearest, the ``c`` within ``r`` (at least one),
    those of ranks ``floor(j c / k)``."""
    def picks(d: torch.Tensor, r: float, k: int) -> torch.Tensor:
        order = torch.argsort(d)[:pool]
        c = max(int((d[order] <= r).sum()), 1)
        return order[[j * c // k for j in range(k)]]
    return picks


@pytest.mark.parametrize("pool", [0, 20])
def test_grouping_at_given_centres_against_a_brute_force_loop(pool):
    """``SetAbstraction(pool=P).group`` at centres that are not points: per centre and scale the
    picks of :func:`_nearest_picks` (``pool`` 0) or :func:`_spread_picks`, offsets over the radius
    beside the features, the scale's MLP, max over the group; scales concatenated. Batch-norm
    buffers perturbed."""
    g = torch.Generator().manual_seed(3 + pool)
    torch.manual_seed(3 + pool)
    layer = SetAbstraction(5, 4, (0.8, 2.0), (4, 8), ((16,), (8, 12)), pool=pool)
    for m in layer.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    layer.eval()
    picks = _spread_picks(pool) if pool else _nearest_picks
    xyz, feat = torch.rand(2, 60, 3, generator=g) * 4, torch.randn(2, 60, 5, generator=g)
    centres = torch.rand(2, 4, 3, generator=g) * 4
    with torch.no_grad():
        got = layer.group(xyz, feat, centres)
        want = torch.zeros(2, 4, 28)
        for b in range(2):
            for s in range(4):
                d = (xyz[b] - centres[b, s]).norm(dim=1)
                cols = []
                for r, k, mlp in zip(layer.radii, layer.nsamples, layer.mlps):
                    nbr = picks(d, r, k)
                    x = torch.cat([(xyz[b, nbr] - centres[b, s]) / r, feat[b, nbr]], 1)
                    cols.append(mlp(x).max(0).values)
                want[b, s] = torch.cat(cols)
        assert got.shape == (2, 4, 28) and torch.allclose(got, want, atol=1e-5)
        fps_centres, fps_feat = layer(xyz, feat)                 # forward = FPS centres, then group
        assert torch.allclose(fps_feat, layer.group(xyz, feat, fps_centres))
        if pool:                                                 # the spread picks differ from the nearest
            nearest = SetAbstraction(5, 4, (0.8, 2.0), (4, 8), ((16,), (8, 12))).eval()
            nearest.load_state_dict(layer.state_dict())
            assert not torch.allclose(got, nearest.group(xyz, feat, centres), atol=1e-3)
    with pytest.raises(ValueError, match="pool"):
        SetAbstraction(5, 4, (0.8,), (4,), ((16,),), pool=-1)


def test_candidates_are_each_class_s_best_points_moved_by_their_votes():
    """Per-point class scores and votes set through forward hooks (random scores, no ties; vote =
    a fixed offset): the candidates are the 24 best points of Car, then of Pedestrian, then of
    Cyclist, the box origins those points plus the offset, and the class / box heads read the
    features grouped there."""
    model = tiny_vote().eval()
    pts = synthetic_frame(0)[0]
    shift = torch.tensor([0.3, -0.2, 0.1])
    scores = torch.randn(1, 512, 3, generator=torch.Generator().manual_seed(4))
    model.seg_head.register_forward_hook(lambda m, i, o: scores.clone())
    model.vote_head.register_forward_hook(lambda m, i, o: shift.expand(*o.shape[:2], 3).clone())
    with torch.no_grad():
        h = model.head(pts)
        want = torch.cat([torch.argsort(scores[0, :, k], descending=True)[:24] for k in range(3)])
        assert h["index"][0].tolist() == want.tolist()
        assert torch.allclose(h["xyz"][0], pts[0, want, :3] + shift)
        agg = model.aggregation.group(pts[..., :3], h["feat"], pts[:, want, :3] + shift)
        assert torch.allclose(h["cls"], model.cls_head(agg), atol=1e-5)
        assert torch.allclose(h["reg"], model.reg_head(agg), atol=1e-5)
    dets = model(pts)[0]
    assert len(dets["scores"]) <= 72 and dets["seg_scores"].shape == (512,)


def test_fps_candidates_spread_over_the_voted_centres():
    """``candidate_sampling: fps``: per class, farthest point sampling (from the best) of the voted
    centres of its ``candidate_pool * candidates`` best points, against a brute-force loop. The
    frame's voted centres form two clusters 20 m apart and the best 60 Car points all vote into the
    first: top-k puts every Car candidate there, FPS reaches the second cluster."""
    pts = synthetic_frame(0)[0]
    g = torch.Generator().manual_seed(5)
    scores = torch.randn(1, 512, 3, generator=g)
    scores[0, :60, 0] += 20.0
    scores[0, 256:276, 0] += 10.0
    second = torch.arange(512) >= 256
    centres = torch.where(second[:, None], torch.tensor([25.0, 0.0, 0.0]), torch.tensor([5.0, 0.0, 0.0]))
    centres = (centres + 0.1 * torch.randn(512, 3, generator=g))[None]
    picked = {}
    for sampling in ("topk", "fps"):
        model = tiny(head=dict(TINY["head"], **VOTE, candidate_sampling=sampling, candidate_pool=4)).eval()
        model.seg_head.register_forward_hook(lambda m, i, o: scores.clone())
        model.vote_head.register_forward_hook(lambda m, i, o: centres - pts[..., :3])
        with torch.no_grad():
            h = model.head(pts)
        picked[sampling] = h["index"][0]
        assert torch.allclose(h["xyz"][0], centres[0, h["index"][0]], atol=1e-5)
    want = []
    for k in range(3):
        pool = torch.argsort(scores[0, :, k], descending=True)[:96]
        c = centres[0, pool]
        chosen, d = [0], ((c - c[0]) ** 2).sum(1)
        for _ in range(23):
            j = int(torch.argmax(d))
            chosen.append(j)
            d = torch.minimum(d, ((c - c[j]) ** 2).sum(1))
        want += pool[chosen].tolist()
    assert picked["fps"].tolist() == want
    assert not second[picked["topk"][:24]].any() and second[picked["fps"][:24]].any()
    with pytest.raises(ValueError, match="candidate_sampling"):
        tiny(head=dict(TINY["head"], **VOTE, candidate_sampling="random"))
    with pytest.raises(ValueError, match="score_target"):
        tiny(head=dict(TINY["head"], score_target="centre"))


def test_vote_output_contract_and_gradients():
    model = tiny_vote()
    a, b = synthetic_frame(0), synthetic_frame(1, ignored=False)
    points = torch.cat([a[0], b[0]])
    assert model.cls_head[0].linear.in_features == model.aggregation.out_dim == 64
    assert model.seg_head[0].linear.in_features == model.feature_dim == model.vote_head[0].linear.in_features
    out = model.train()(points, a[1] + b[1], a[2] + b[2])
    terms = ("ssd_cls", "ssd_reg", "ssd_corner", "ssd_seg", "ssd_vote", "plugin")
    assert torch.allclose(out["loss"], sum(out[k] for k in terms))
    assert all(float(out[k].detach()) > 0 for k in terms[:5])
    out["loss"].backward()
    for part in (model.seg_head, model.vote_head, model.aggregation, model.cls_head, model.reg_head, model.backbone):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters()), part
    with pytest.raises(ValueError, match="aggregate"):
        tiny(head=dict(aggregate="voted"))


# ------------------------------------------------------------------------------- command line



def test_detect_train_predict_eval_end_to_end(capsys, tmp_path):
    cfg = load_preset("det-sim-ssd")
    cfg["model"].update(json.loads(json.dumps(TINY)))
    cfg["data"].update(num_points=512, train_size=2, val_size=1, test_size=1, cache=None)
    cfg["train"].update(epochs=1, batch_size=2)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "run"
    code, text, err = run(capsys, "detect", "train", "--config", str(tmp_path / "tiny.yaml"), "--out", str(out),
                          "--no-progress", "--json")
    assert code == 0, err
    metrics = json.loads(text.strip().splitlines()[-1])
    assert metrics["task"] == "detection" and "test_car_3d_moderate" in metrics
    root = tmp_path / "kitti"
    write_simulated_kitti(root, 2, seed=5)
    code, text, err = run(capsys, "detect", "predict", "--checkpoint", str(out / "best.pt"), "--data",
                          f"kitti:{root}", "--split", "training", "--out", str(tmp_path / "pred"), "--json",
                          "--no-progress")
    assert code == 0, err
    assert json.loads(text)["frames"] == 2
    code, text, err = run(capsys, "detect", "eval", "--data", f"kitti:{root}", "--predictions", str(tmp_path / "pred"),
                          "--json")
    assert code == 0, err
    res = json.loads(text)
    assert set(res) == {"car", "pedestrian", "cyclist"} and 0 <= res["car"]["3d_r40"]["moderate"] <= 100
