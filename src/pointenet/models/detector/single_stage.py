"""PointSSD: a single-stage point-based 3D detector (3DSSD / IA-SSD family) on the PointRCNN
backbone, a second host of the PointeNet plug-in.

Yang et al., "3DSSD: Point-based 3D Single Stage Object Detector" (CVPR 2020) and Zhang et al.,
"Not All Points Are Equal: Learning Highly Efficient Point-based Detectors for 3D LiDAR Point
Clouds" (IA-SSD, CVPR 2022), reduced to one dense head on the features PointRCNN's stage 1 sees,
either on every point or on the features grouped around the voted centres of candidate points
(``head.aggregate``, below):

1. **Features**: the :class:`~.backbone.PointNet2Backbone` features of every input point,
   concatenated row by row with the plug-in's (``plugin: mge | mge_dse | mge_dse_nod``), exactly as
   :class:`~.detector.PointRCNN` builds them (the shared :class:`~.detector.PointDetector`).
2. **Head**, per point (per candidate with ``aggregate: vote``): class logits ``[N, K]`` (one
   sigmoid per class) and a residual box code ``[N, 8]`` (:class:`~.coders.ResidualCoder` with a
   sin / cos heading) against a box of the class's mean size and yaw 0 on the point: its first
   three entries are the **vote**, the offset from the point to the object centre (over the mean
   size's BEV diagonal, and height), then the log sizes over the mean size and
   ``(cos yaw - 1, sin yaw)``, or with ``head.heading: axis`` those of twice the yaw (the yaw
   modulo pi: :data:`HEADINGS`; the corner loss then measures to the nearer of the box and its
   half turn). The voted centre of a point is its decoded box centre.
3. **Centre-ness-aware confidence** (3DSSD): the classification target of a foreground point is
   *set to* the centre-ness of its voted centre in its ground-truth box (:func:`centreness`, 0 when
   the vote leaves the box), 0 for background; the class score therefore ranks points by how
   close to the centre they vote, and is the box's confidence. Trained with the soft-target
   sigmoid focal loss (:func:`soft_focal_loss`, the focal loss where targets are 0 / 1). With
   ``head.score_target: iou`` the target is instead the 3D IoU of the point's predicted box with
   its ground-truth box (IoU-aware confidence).
4. **Inference**: the ``pre_nms`` best scoring points (score at least ``score_thresh``), their
   decoded boxes, rotated BEV NMS per class (:func:`nms_per_class`), at most ``max_detections``.

Training labels are PointRCNN's stage-1 ones (:func:`~.targets.point_targets`: inside a box of a
detected class, foreground; in its ``gt_margin`` or in a box labelled -1, ignored). Losses:
``ssd_cls`` (focal, over the points not ignored, normalised by the foreground count),
``ssd_reg`` (smooth-L1, ``beta``, summed over the code, mean over foreground points, times
``reg_weight``), ``ssd_corner`` (smooth-L1 of the eight corner distances between decoded and
true boxes, times ``corner_weight``), ``plugin`` (the plug-in's DSE loss on the foreground labels,
times ``plugin_weight``, as in PointRCNN); ``loss`` is their sum.

**Vote-centred aggregation** (``head.aggregate: vote``, 3DSSD's candidate layer with IA-SSD's
class-aware candidate sampling): a per-point class head (``ssd_seg``, the hard-target focal loss on
the point labels) and a per-point vote head (``ssd_vote``: smooth-L1 of the offset from a
foreground point to its box's centre, metres, times ``vote_weight``); for each class, the
``candidates`` points of the frame with the best score of that class (so that the many points of
cars do not crowd out pedestrians and cyclists; ``candidate_sampling``, below); at each
candidate's voted centre (point + vote, not back-propagated) a multi-scale set-abstraction group
of the backbone's point features (``vote_radii``, ``vote_nsamples``, ``vote_mlps``; with
``vote_pool`` P > 0 each group's points are spread over those of the P nearest within the radius,
:func:`~pointenet.ops.grouping.spread_ball_query`, instead of the ``vote_nsamples`` nearest, which
on a dense car are a patch of one side of it); the class
and box heads above run on those aggregated features, each candidate's box coded against a
mean-size box on its voted centre and labelled with its point's label. With ``aggregate: none``
every input point is a candidate and its own features predict its box (no vote head, no
grouping). ``candidate_sampling: fps`` spreads each class's candidates over its objects:
farthest point sampling of the voted centres of the class's ``candidate_pool * candidates`` best
scoring points, starting from the best (3DSSD's F-FPS idea on voted centres; with ``topk`` the
best points of a frame can all lie on its nearest cars). Not here: IA-SSD's hierarchical
instance-aware down-sampling (one candidate layer on the backbone's output).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...ops import gather
from ...ops.fps import farthest_point_sample
from ...ops.boxes import iou_3d_aligned, nms_rotated
from ..registry import register_model
from .backbone import SetAbstraction
from .blocks import class_head, mlp_head
from .canonical import canonical_transform
from .coders import ResidualCoder
from .losses import corner_loss
from .detector import CLASSES, PointDetector, _merged, point_boxes
from .targets import flat_box_index

#: Options of the head (``head:``): hidden widths, labels, losses, inference.
SSD_DEFAULTS = dict(head_dims=(128, 128), gt_margin=0.2, focal_alpha=0.25, focal_gamma=2.0, reg_weight=1.0,
                    corner_weight=1.0, beta=1.0 / 9.0, pre_nms=1024, score_thresh=0.05, nms_thresh=0.1,
                    max_detections=100, aggregate="none", candidates=128, candidate_sampling="topk",
                    candidate_pool=4, vote_radii=(1.6, 3.2), vote_nsamples=(16, 32),
                    vote_mlps=((64, 128), (64, 128)), vote_pool=0, vote_weight=1.0, heading="full",
                    score_target="centreness")
#: Where the box heads look (``head.aggregate``): each point's own features (``none``), or the
#: features grouped around the voted centres of the best scoring candidate points (``vote``).
AGGREGATES = ("none", "vote")
#: How each class's candidates are chosen (``head.candidate_sampling``): its ``candidates`` best
#: scoring points (``topk``), or farthest point sampling of the voted centres of its
#: ``candidate_pool * candidates`` best scoring points (``fps``: spread over the objects).
CANDIDATE_SAMPLINGS = ("topk", "fps")
#: What the box code's heading holds (``head.heading``): the yaw over a full turn (``full``), or
#: modulo a half turn (``axis``: :class:`~.coders.ResidualCoder`'s ``symmetric_heading``; a box
#: and its half turn are the same box for the 3D IoU, and a front / back symmetric object gives no
#: cue to tell them apart).
HEADINGS = ("full", "axis")
#: What a foreground candidate's class score is trained towards (``head.score_target``): the
#: centre-ness of its predicted centre in its box (``centreness``, 3DSSD), or the 3D IoU of its
#: predicted box with that box (``iou``: the score then ranks boxes by their overlap, which is
#: what NMS and AP reward).
SCORE_TARGETS = ("centreness", "iou")


# ---------------------------------------------------------------------------------- targets


def centreness(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """3DSSD's centre-ness of each point in its box: ``points [N, 3+]``, ``boxes [N, 7]`` -> ``[N]``.

    In the box frame (x along the heading), with ``f, b``, ``l, r``, ``t, d`` the distances to the
    two faces across the length, width and height,
    ``c = (min(f, b) / max(f, b) * min(l, r) / max(l, r) * min(t, d) / max(t, d)) ** (1/3)``:
    1 at the centre, 0 on a face, 0 outside the box."""
    local = canonical_transform(points[:, None, :3], boxes)[:, 0].abs()
    half = boxes[:, 3:6] / 2
    ratio = ((half - local) / (half + local).clamp_min(1e-6)).clamp(0.0, 1.0)
    return ratio.prod(-1).pow(1.0 / 3.0)


def class_targets(fg: torch.Tensor, cls: torch.Tensor, fg_centreness: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Soft one-hot classification targets ``[B, N, K]``: the centre-ness ``fg_centreness [F]`` of
    each foreground point (in the order of ``nonzero(fg == 1)``) in its class column ``cls [B, N]``,
    0 elsewhere."""
    target = fg_centreness.new_zeros(*fg.shape, num_classes)
    b, i = torch.nonzero(fg == 1, as_tuple=True)
    target[b, i, cls[b, i]] = fg_centreness
    return target


# ------------------------------------------------------------------------------------ losses


def soft_focal_loss(logits: torch.Tensor, targets: torch.Tensor, gamma: float = 2.0,
                    alpha: float | None = 0.25) -> torch.Tensor:
    """Sigmoid focal loss with soft targets in [0, 1] (the quality focal loss of Li et al. 2020):
    ``BCE(z, t) * |sigmoid(z) - t| ** gamma * alpha_t``, ``alpha_t = alpha`` where ``t > 0`` and
    ``1 - alpha`` where ``t = 0`` (``alpha`` None: 1). With 0 / 1 targets it is
    :func:`pointenet.nn.dse.focal_loss`. Elementwise: ``[...]`` -> ``[...]``."""
    t = targets.to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    loss = bce * (torch.sigmoid(logits) - t).abs().pow(gamma)
    if alpha is None or alpha < 0:
        return loss
    return loss * torch.where(t > 0, alpha, 1.0 - alpha)


def focal_class_loss(cls: torch.Tensor, fg: torch.Tensor, pcls: torch.Tensor, fg_target: torch.Tensor,
                     cfg: dict) -> torch.Tensor:
    """Soft focal loss (:func:`soft_focal_loss`) of ``cls [B, N, K]`` against
    :func:`class_targets` (``fg_target [F]`` in the class column of each foreground point), summed
    over the points not ignored (``fg >= 0``), over the foreground count."""
    target = class_targets(fg, pcls, fg_target.to(cls.dtype), cls.shape[-1])
    per = soft_focal_loss(cls, target, cfg["focal_gamma"], cfg["focal_alpha"]).sum(-1)
    return (per * (fg >= 0).to(per.dtype)).sum() / max(int((fg == 1).sum()), 1)


def vote_loss(votes: torch.Tensor, xyz: torch.Tensor, fg: torch.Tensor, pbox: torch.Tensor, gt_boxes,
              beta: float) -> torch.Tensor:
    """Smooth-L1 (``beta``) of each foreground point's vote against the offset from the point to its
    box's centre (metres), summed over x, y, z, mean over the foreground points.
    Shapes: ``votes / xyz [B, N, 3]``, ``fg / pbox [B, N]``, ``gt_boxes`` one ``[M_b, 7]`` per frame."""
    b, i = torch.nonzero(fg == 1, as_tuple=True)
    if not len(b):
        return votes.sum() * 0.0
    centres = torch.cat(gt_boxes)[flat_box_index(pbox, gt_boxes)[b, i], :3].to(votes.dtype)
    return F.smooth_l1_loss(votes[b, i], centres - xyz[b, i], beta=beta, reduction="none").sum(1).mean()


def ssd_loss(coder: ResidualCoder, mean_sizes: torch.Tensor, cfg: dict, xyz, cls, reg, fg, pcls, pbox,
             gt_boxes) -> dict:
    """The head's losses of a batch (see the module docstring): ``ssd_cls``, ``ssd_reg``,
    ``ssd_corner``, and ``fg_centreness`` (the mean class target of the foreground points, the
    centre-ness or IoU of ``head.score_target``, detached).

    Shapes: ``xyz [B, N, 3]``, ``cls [B, N, K]``, ``reg [B, N, 8]``, ``fg / pcls / pbox [B, N]``
    (:func:`~.targets.point_targets`), ``gt_boxes`` one ``[M_b, 7]`` per frame, ``mean_sizes [K, 3]``."""
    b, i = torch.nonzero(fg == 1, as_tuple=True)
    if len(b):
        boxes = torch.cat(gt_boxes)[flat_box_index(pbox, gt_boxes)[b, i]]
        mean = mean_sizes[pcls[b, i]].to(xyz.dtype)
        pred = point_boxes(coder, xyz[b, i], reg[b, i], mean)
        with torch.no_grad():
            t = (iou_3d_aligned(pred, boxes) if cfg["score_target"] == "iou"
                 else centreness(pred[:, :3], boxes)).to(cls.dtype)
        code = coder.encode(boxes, coder.anchors_from_points(xyz[b, i], mean)).to(reg.dtype)
        reg_loss = F.smooth_l1_loss(reg[b, i], code, beta=cfg["beta"], reduction="none").sum(1).mean()
        corners = corner_loss(pred, boxes, coder.symmetric_heading)
    else:
        t = cls.new_zeros(0)
        reg_loss = corners = reg.sum() * 0.0
    return {"ssd_cls": focal_class_loss(cls, fg, pcls, t, cfg), "ssd_reg": reg_loss * cfg["reg_weight"],
            "ssd_corner": corners * cfg["corner_weight"], "fg_centreness": t.mean() if len(t) else cls.new_zeros(())}


# ---------------------------------------------------------------------------------- inference


def nms_per_class(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, iou_threshold: float,
                  max_out: int) -> torch.Tensor:
    """Rotated BEV NMS (:func:`~pointenet.ops.boxes.nms_rotated`) within each class, then the best
    ``max_out`` over all classes: ``boxes [P, 7]``, ``scores [P]``, ``labels [P]`` -> indices
    ``[K]`` into ``P``, by descending score."""
    kept = []
    for k in labels.unique().tolist():
        idx = torch.nonzero(labels == k).squeeze(1)
        kept.append(idx[nms_rotated(boxes[idx], scores[idx], iou_threshold, max_out=max_out)])
    if not kept:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    keep = torch.cat(kept)
    order = torch.sort(scores[keep], descending=True, stable=True).indices[:max_out]
    return keep[order]


# ------------------------------------------------------------------------------------ the model

#: The loss terms ``loss`` sums (``ssd_seg`` / ``ssd_vote`` only with ``aggregate: vote``).
LOSS_TERMS = ("ssd_cls", "ssd_reg", "ssd_corner", "ssd_seg", "ssd_vote", "plugin")


@register_model("point-ssd", task="detection")
class PointSSD(PointDetector):
    """Single-stage point-based detector, 3DSSD-style centre-ness-aware (see
    :mod:`pointenet.models.detector.single_stage`).

    Args:
        classes: detected KITTI types (default Car, Pedestrian, Cyclist).
        mean_sizes: ``{class: (l, w, h)}``; default :data:`~.detector.MEAN_SIZES`.
        in_channels: 4 (xyz + reflectance) or 3.
        num_points: points per frame the model is built for (recorded; frames may differ).
        backbone: :class:`~.backbone.PointNet2Backbone` arguments (default
            :data:`~.backbone.KITTI_BACKBONE`).
        plugin: ``none``, ``mge``, ``mge_dse`` or ``mge_dse_nod``.
        plugin_size: ``kitti`` or ``slim`` (:data:`~pointenet.models.scene.SCENE_SIZES`).
        plugin_args: more :class:`~pointenet.models.scene.PointeNetPlugin` arguments.
        plugin_weight: weight of the plug-in's DSE loss.
        head: head options (:data:`SSD_DEFAULTS`).

    ``forward(points [B, N, 3 + extra])`` in eval mode returns one dict per frame: ``boxes [K, 7]``
    (LiDAR frame), ``scores [K]``, ``labels [K]``, ``seg_scores [N]`` (each point's best class
    score, i.e. its predicted centre-ness: a foreground point scores below 0.5 unless its vote lands
    near the centre, so ``seg_iou`` reads lower than PointRCNN's) and ``dse_scores [N]`` (or None).
    In training mode, ``forward(points, gt_boxes, gt_labels)`` (label -1: ignored) returns the
    scalar losses (``loss`` the total), ``fg_centreness`` and ``seg_correct`` / ``seg_count``.
    """

    def __init__(self, classes=CLASSES, mean_sizes: dict | None = None, in_channels: int = 4,
                 num_points: int = 16384, backbone: dict | None = None, plugin: str = "none",
                 plugin_size: str = "kitti", plugin_args: dict | None = None, plugin_weight: float = 1.0,
                 head: dict | None = None):
        super().__init__(classes, mean_sizes, in_channels, num_points, plugin)
        self.head_cfg = _merged(SSD_DEFAULTS, head, "head")
        self._build_features(backbone, plugin, plugin_size, plugin_args, plugin_weight)
        c, k = self.head_cfg, len(self.classes)
        if c["heading"] not in HEADINGS:
            raise ValueError(f"unknown head.heading {c['heading']!r}; choose one of {HEADINGS}")
        self.coder = ResidualCoder(encode_angle_by_sincos=True, symmetric_heading=c["heading"] == "axis")
        if c["aggregate"] not in AGGREGATES:
            raise ValueError(f"unknown head.aggregate {c['aggregate']!r}; choose one of {AGGREGATES}")
        if c["score_target"] not in SCORE_TARGETS:
            raise ValueError(f"unknown head.score_target {c['score_target']!r}; choose one of {SCORE_TARGETS}")
        if c["candidate_sampling"] not in CANDIDATE_SAMPLINGS:
            raise ValueError(f"unknown head.candidate_sampling {c['candidate_sampling']!r}; "
                             f"choose one of {CANDIDATE_SAMPLINGS}")
        hidden, box_dim = list(c["head_dims"]), self.feature_dim
        if c["aggregate"] == "vote":
            self.seg_head = class_head(self.feature_dim, hidden, k)
            self.vote_head = mlp_head(self.feature_dim, hidden, 3)
            self.aggregation = SetAbstraction(self.feature_dim, c["candidates"], c["vote_radii"], c["vote_nsamples"],
                                              c["vote_mlps"], int(c["vote_pool"]))
            box_dim = self.aggregation.out_dim
        self.cls_head = class_head(box_dim, hidden, k)
        self.reg_head = mlp_head(box_dim, hidden, self.coder.code_size)

    @property
    def rpn_cfg(self) -> dict:
        """The head options under PointRCNN's stage-1 name (``tasks/detection.py`` reads
        ``rpn_cfg["gt_margin"]``)."""
        return self.head_cfg

    def head(self, points: torch.Tensor) -> dict:
        """``points [B, N, 3+]`` -> the heads' outputs: ``feat [B, N, C]``, ``plug`` (plug-in output
        or None), ``seg [B, N, K]`` (per-point class logits), ``votes [B, N, 3]`` or None, and per
        box origin (every point, or the voted centres of the ``M = K * candidates`` candidates,
        class by class) ``xyz [B, M, 3]``, ``cls [B, M, K]``, ``reg [B, M, 8]``, ``index [B, M]``
        (the candidates' points, or None)."""
        feat, plug = self.point_features(points)
        xyz = points[..., :3]
        if self.head_cfg["aggregate"] == "none":
            cls = self.cls_head(feat)
            return dict(feat=feat, plug=plug, seg=cls, votes=None, xyz=xyz, cls=cls, reg=self.reg_head(feat),
                        index=None)
        seg, votes = self.seg_head(feat), self.vote_head(feat)
        xyz = xyz.contiguous()
        voted = xyz + votes.detach()
        index = self.candidates(seg.detach(), voted)
        centres = gather(voted, index)
        agg = self.aggregation.group(xyz, feat, centres)
        return dict(feat=feat, plug=plug, seg=seg, votes=votes, xyz=centres, cls=self.cls_head(agg),
                    reg=self.reg_head(agg), index=index)

    def candidates(self, seg: torch.Tensor, voted: torch.Tensor) -> torch.Tensor:
        """Each class's candidate points, class-major: ``seg [B, N, K]`` (per-point class logits),
        ``voted [B, N, 3]`` (voted centres) -> indices ``[B, K * M]`` into ``N``, ``M =
        min(candidates, N)``; by ``head.candidate_sampling`` (:data:`CANDIDATE_SAMPLINGS`)."""
        c, n = self.head_cfg, seg.shape[1]
        m = min(int(c["candidates"]), n)
        if c["candidate_sampling"] == "topk":
            return seg.topk(m, dim=1).indices.transpose(1, 2).reshape(len(seg), -1)
        pool = seg.topk(min(m * int(c["candidate_pool"]), n), dim=1).indices      # [B, P, K], best first
        picks = []
        for k in range(seg.shape[2]):
            idx = pool[..., k].contiguous()
            picks.append(torch.gather(idx, 1, farthest_point_sample(gather(voted, idx), m)))  # from the best
        return torch.cat(picks, 1)

    def _train_forward(self, points, gt_boxes, gt_labels) -> dict:
        h = self.head(points)
        c = self.head_cfg
        gt_boxes, gt_labels, fg, pcls, pbox = self.point_labels(points, gt_boxes, gt_labels, c["gt_margin"])
        if h["index"] is None:
            out = ssd_loss(self.coder, self.mean_sizes, c, h["xyz"], h["cls"], h["reg"], fg, pcls, pbox, gt_boxes)
        else:
            take = lambda t: torch.gather(t, 1, h["index"])       # noqa: E731  the candidates' labels
            out = ssd_loss(self.coder, self.mean_sizes, c, h["xyz"], h["cls"], h["reg"], take(fg), take(pcls),
                           take(pbox), gt_boxes)
            out["ssd_seg"] = focal_class_loss(h["seg"], fg, pcls, h["seg"].new_ones(int((fg == 1).sum())), c)
            out["ssd_vote"] = vote_loss(h["votes"], points[..., :3], fg, pbox, gt_boxes, c["beta"]) * c["vote_weight"]
        out["plugin"] = self.plugin_loss(h["plug"], fg, h["feat"])
        out["loss"] = sum(out[k] for k in LOSS_TERMS if k in out)
        out.update(self.seg_stats(h["seg"].detach().sigmoid().max(-1).values, fg))
        return out

    @torch.no_grad()
    def detections(self, xyz: torch.Tensor, cls: torch.Tensor, reg: torch.Tensor) -> dict:
        """One frame's detections: ``xyz [N, 3]``, ``cls [N, K]``, ``reg [N, 8]`` -> ``{boxes [D, 7],
        scores [D], labels [D]}`` (top-k, score threshold, decoding, NMS per class)."""
        c = self.head_cfg
        score, label = cls.float().sigmoid().max(-1)
        top = score.topk(min(int(c["pre_nms"]), len(score))).indices
        top = top[score[top] >= c["score_thresh"]]
        boxes = point_boxes(self.coder, xyz[top].float(), reg[top].float(), self.mean_sizes[label[top]])
        keep = nms_per_class(boxes, score[top], label[top], c["nms_thresh"], int(c["max_detections"]))
        return {"boxes": boxes[keep], "scores": score[top][keep], "labels": label[top][keep]}

    @torch.no_grad()
    def _detect(self, points: torch.Tensor) -> list[dict]:
        h = self.head(points)
        seg, dse = h["seg"].sigmoid().max(-1).values, self.dse_scores(h["plug"])
        out = []
        for b in range(len(points)):
            out.append(self.detections(h["xyz"][b], h["cls"][b], h["reg"][b]))
            out[-1]["seg_scores"] = seg[b]
            out[-1]["dse_scores"] = dse[b] if dse is not None else None
        return out
