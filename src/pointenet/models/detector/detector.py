"""The PointRCNN-style detector: backbone and plug-in features, stage-1 proposals, stage-2
refinement, joint losses (see :mod:`pointenet.models.detector`); and :class:`PointDetector`, the
parts every point-based detector here shares (also the base of
:class:`~pointenet.models.detector.single_stage.PointSSD`)."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from ...ops.boxes import nms_rotated
from ..registry import register_model
from ..scene import PointeNetPlugin
from .backbone import KITTI_BACKBONE, PointNet2Backbone
from .blocks import class_head, mlp_head
from .canonical import boxes_from_canonical, canonical_anchors
from .coders import BinBasedCoder, ResidualCoder
from .heads import RefineNet, pool_roi_points
from .losses import rcnn_loss, rpn_loss
from .targets import jitter_boxes, point_targets, sample_rois

CLASSES = ("Car", "Pedestrian", "Cyclist")
#: Mean (l, w, h) per class, metres (KITTI's, as OpenPCDet's PointRCNN).
MEAN_SIZES = {"Car": (3.9, 1.6, 1.56), "Pedestrian": (0.8, 0.6, 1.73), "Cyclist": (1.76, 0.6, 1.73)}
PLUGINS = ("none", "mge", "mge_dse", "mge_dse_nod")
#: Box codes of stage 1: PointRCNN's bins, or residuals against a mean-size box on the point.
BOX_CODERS = ("bin", "residual")

#: Defaults of stage 1 (``rpn``) and stage 2 (``rcnn``); PointRCNN / OpenPCDet values.
RPN_DEFAULTS = dict(head_dim=128, loc_scope=3.0, loc_bin_size=0.5, num_heading_bin=12, gt_margin=0.2,
                    pre_nms_train=9000, post_nms_train=512, pre_nms_test=9000, post_nms_test=100,
                    nms_train=0.8, nms_test=0.85, focal_alpha=0.25, focal_gamma=2.0, size_weight=3.0,
                    reg_weight=1.0, beta=1.0, proposal_nms="agnostic")
#: Stage-1 proposal selection: every point proposes a box of its best scoring class; one top-k and
#: NMS over all points (``agnostic``, PointRCNN), or a top-k and NMS among the points of each class
#: (``per_class``: each class keeps up to ``post_nms_*`` proposals, so that the few points of
#: pedestrians and cyclists are not crowded out by the many of cars).
PROPOSAL_NMS = ("agnostic", "per_class")
RCNN_DEFAULTS = dict(pool_margin=1.0, num_points=512, local_dim=128, merge_dim=128, mlps=(128, 256, 512),
                     head_dims=(256, 256), roi_per_image=128, fg_ratio=0.5, reg_fg_thresh=0.55,
                     cls_fg_thresh=0.6, cls_bg_thresh=0.45, gt_jitter=4, depth_norm=70.0, score_thresh=0.1,
                     nms_thresh=0.1, max_detections=100, corner_weight=1.0, beta=1.0 / 9.0)


def _merged(defaults: dict, given: dict | None, what: str) -> dict:
    cfg = copy.deepcopy(defaults)
    unknown = sorted(set(given or {}) - set(cfg))
    if unknown:
        raise ValueError(f"unknown {what} option(s) {unknown}; known: {sorted(cfg)}")
    cfg.update(given or {})
    return cfg


def _check_plugin(plugin: str) -> None:
    if plugin not in PLUGINS:
        raise ValueError(f"unknown plugin {plugin!r}; choose one of {PLUGINS}")


def point_boxes(coder: BinBasedCoder | ResidualCoder, xyz: torch.Tensor, reg: torch.Tensor,
                mean_size: torch.Tensor) -> torch.Tensor:
    """Boxes ``[N, 7]`` of points ``xyz [N, 3]`` from their codes ``reg [N, code]`` and the mean
    sizes ``mean_size [N, 3]`` of their classes; a :class:`ResidualCoder` decodes against a
    mean-size, yaw-0 box on the point (log sizes clamped to [-5, 5]); sizes floored at 0.1 m."""
    if isinstance(coder, ResidualCoder):
        code = torch.cat([reg[:, :3], reg[:, 3:6].clamp(-5.0, 5.0), reg[:, 6:]], 1)   # exp stays finite
        boxes = coder.decode(code, coder.anchors_from_points(xyz, mean_size))
    else:
        boxes = coder.decode(xyz, reg, mean_size)
    return torch.cat([boxes[:, :3], boxes[:, 3:6].clamp_min(0.1), boxes[:, 6:]], 1)


class PointDetector(nn.Module):
    """What the point-based detectors share: the classes and their mean sizes, the PointNet++
    backbone and the optional PointeNet plug-in with their row-aligned per-point features, the
    per-point training labels, the plug-in's DSE loss, the train / eval dispatch of ``forward``
    and the synthetic :meth:`example_inputs`.

    A subclass calls ``super().__init__(...)``, then :meth:`_build_features`, then builds its
    heads on :attr:`feature_dim` channels, and defines ``_train_forward(points, gt_boxes,
    gt_labels) -> dict`` and ``_detect(points) -> list[dict]``.

    Args:
        classes, mean_sizes, in_channels, num_points, plugin: as :class:`PointRCNN`.
    """

    def __init__(self, classes=CLASSES, mean_sizes: dict | None = None, in_channels: int = 4,
                 num_points: int = 16384, plugin: str = "none"):
        super().__init__()
        _check_plugin(plugin)
        self.classes, self.in_channels, self.num_points = list(classes), int(in_channels), int(num_points)
        sizes = dict(MEAN_SIZES, **(mean_sizes or {}))
        missing = [c for c in self.classes if c not in sizes]
        if missing:
            raise ValueError(f"no mean size for class(es) {missing}; give mean_sizes")
        self.register_buffer("mean_sizes", torch.tensor([sizes[c] for c in self.classes], dtype=torch.float32))

    def _build_features(self, backbone: dict | None, plugin: str, plugin_size: str, plugin_args: dict | None,
                        plugin_weight: float) -> None:
        """The backbone and, unless ``plugin`` is ``none``, the plug-in on the same points."""
        self.backbone = PointNet2Backbone(self.in_channels, **_merged(KITTI_BACKBONE, backbone, "backbone"))
        self.plugin_name, self.plugin_weight = plugin, float(plugin_weight)
        self.plugin = None
        if plugin != "none":
            self.plugin = PointeNetPlugin(plugin, size=plugin_size, in_channels=self.in_channels,
                                          **(plugin_args or {}))

    @property
    def feature_dim(self) -> int:
        """Channels of the per-point features the heads see (backbone + plug-in)."""
        return self.backbone.out_dim + (self.plugin.out_channels if self.plugin is not None else 0)

    def min_points(self) -> int:
        n = self.backbone.min_points
        return max(n, self.plugin.min_points()) if self.plugin is not None else n

    def point_features(self, points: torch.Tensor):
        """``points [B, N, 3+]`` -> ``(features [B, N, C_b + C_p], plug-in output dict or None)``;
        row ``i`` of the features belongs to point ``i``."""
        if points.dim() != 3 or points.shape[-1] < self.in_channels:
            raise ValueError(f"points must be [B, N, {self.in_channels}], got {list(points.shape)}")
        if not torch.isfinite(points).all():
            raise ValueError("points hold NaN or infinite values")
        if points.shape[1] < self.min_points():
            raise ValueError(f"too few points: this detector needs at least {self.min_points()} per frame, "
                             f"got {points.shape[1]}")
        points = points[..., :self.in_channels]
        feat = self.backbone(points)
        if self.plugin is None:
            return feat, None
        out = self.plugin(points)
        return torch.cat([feat, out["features"]], -1), out

    def point_labels(self, points: torch.Tensor, gt_boxes, gt_labels, margin: float):
        """Ground truth on the points' device and per-point labels of a batch: ``points [B, N, 3+]``,
        ``gt_boxes`` / ``gt_labels`` one ``[M_b, 7]`` / ``[M_b]`` per frame -> ``(gt_boxes,
        gt_labels, fg, cls, box_index)``, the last three ``[B, N]`` (:func:`~.targets.point_targets`
        with ``margin``)."""
        dev = points.device
        gt_boxes = [g.to(dev, points.dtype).reshape(-1, 7) for g in gt_boxes]
        gt_labels = [g.to(dev).long().reshape(-1) for g in gt_labels]
        tg = [point_targets(points[b, :, :3], gt_boxes[b], gt_labels[b], margin) for b in range(len(points))]
        fg, pcls, pbox = (torch.stack(t) for t in zip(*tg))
        return gt_boxes, gt_labels, fg, pcls, pbox

    def plugin_loss(self, plug: dict | None, fg: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """The plug-in's DSE loss on the point labels ``fg [B, N]`` times ``plugin_weight`` (a zero
        like ``like`` without a plug-in)."""
        return self.plugin.loss(plug, fg) * self.plugin_weight if self.plugin is not None else like.new_zeros(())

    @staticmethod
    def dse_scores(plug: dict | None) -> torch.Tensor | None:
        """The plug-in's DSE foreground probability ``[B, N]``, or None (no plug-in, or no DSE)."""
        return plug["dse"].prob if plug is not None and plug.get("dse") is not None else None

    @staticmethod
    @torch.no_grad()
    def seg_stats(scores: torch.Tensor, fg: torch.Tensor) -> dict:
        """``seg_correct`` / ``seg_count``: points (not ignored) whose ``scores [B, N] > 0.5`` agrees
        with ``fg [B, N]``, and the points not ignored."""
        pred = (scores > 0.5).long()
        valid = fg >= 0
        return {"seg_correct": int(((pred == fg) & valid).sum()), "seg_count": int(valid.sum())}

    def forward(self, points: torch.Tensor, gt_boxes=None, gt_labels=None):
        if self.training:
            if gt_boxes is None or gt_labels is None:
                raise ValueError(f"{type(self).__name__} in training mode needs gt_boxes and gt_labels "
                                 f"(one tensor per frame)")
            return self._train_forward(points, list(gt_boxes), list(gt_labels))
        return self._detect(points)

    def example_inputs(self, batch: int, training: bool = False):
        """A synthetic frame per batch element (ground, one car of points) for shape/FLOP reports:
        ``(points [B, num_points, in_channels],)`` plus, with ``training``, one box and label per frame."""
        g = torch.Generator().manual_seed(0)
        n = self.num_points
        pts = torch.rand(batch, n, self.in_channels, generator=g)
        pts[..., :3] = pts[..., :3] * torch.tensor([60.0, 40.0, 0.2]) + torch.tensor([0.0, -20.0, -1.8])
        car = torch.tensor([12.0, 2.0, -0.95, 3.9, 1.6, 1.56, 0.3])
        m = n // 8
        local = (torch.rand(batch, m, 3, generator=g) - 0.5) * car[3:6] * 0.95
        c, s = math.cos(0.3), math.sin(0.3)
        pts[:, :m, 0] = car[0] + c * local[..., 0] - s * local[..., 1]
        pts[:, :m, 1] = car[1] + s * local[..., 0] + c * local[..., 1]
        pts[:, :m, 2] = car[2] + local[..., 2]
        if not training:
            return (pts,)
        return pts, [car[None].clone() for _ in range(batch)], [torch.zeros(1, dtype=torch.long)] * batch


@register_model("pointrcnn", task="detection")
class PointRCNN(PointDetector):
    """PointRCNN-style detector (see :mod:`pointenet.models.detector`).

    Args:
        classes: detected KITTI types (default Car, Pedestrian, Cyclist).
        mean_sizes: ``{class: (l, w, h)}``; default :data:`MEAN_SIZES`.
        in_channels: 4 (xyz + reflectance) or 3.
        num_points: points per frame the model is built for (recorded; frames may differ).
        backbone: :class:`PointNet2Backbone` arguments (default :data:`KITTI_BACKBONE`).
        plugin: ``none``, ``mge``, ``mge_dse`` or ``mge_dse_nod`` (the rows of Tab. 7).
        plugin_size: ``kitti`` or ``slim`` (:data:`~pointenet.models.scene.SCENE_SIZES`).
        plugin_args: more :class:`~pointenet.models.scene.PointeNetPlugin` arguments.
        plugin_weight: weight of the plug-in's DSE loss.
        rpn, rcnn: stage options (:data:`RPN_DEFAULTS`, :data:`RCNN_DEFAULTS`); ``rpn["beta"]`` and
            ``rcnn["beta"]`` are the smooth-L1 betas of the two stages' box regressions.
        box_coder: stage 1's box code, ``bin`` (:class:`BinBasedCoder`, PointRCNN) or ``residual``
            (:class:`ResidualCoder` with a sin / cos heading, against a box of the class's mean
            size and yaw 0 centred on the point).
        head_norm: normalisation in the stage-2 refinement network, ``bn`` or ``none``.
    """

    def __init__(self, classes=CLASSES, mean_sizes: dict | None = None, in_channels: int = 4,
                 num_points: int = 16384, backbone: dict | None = None, plugin: str = "none",
                 plugin_size: str = "kitti", plugin_args: dict | None = None, plugin_weight: float = 1.0,
                 rpn: dict | None = None, rcnn: dict | None = None, box_coder: str = "bin",
                 head_norm: str = "bn"):
        _check_plugin(plugin)
        if box_coder not in BOX_CODERS:
            raise ValueError(f"unknown box_coder {box_coder!r}; choose one of {BOX_CODERS}")
        super().__init__(classes, mean_sizes, in_channels, num_points, plugin)
        self.rpn_cfg, self.rcnn_cfg = _merged(RPN_DEFAULTS, rpn, "rpn"), _merged(RCNN_DEFAULTS, rcnn, "rcnn")
        if self.rpn_cfg["proposal_nms"] not in PROPOSAL_NMS:
            raise ValueError(f"unknown rpn.proposal_nms {self.rpn_cfg['proposal_nms']!r}; choose one of {PROPOSAL_NMS}")
        self._build_features(backbone, plugin, plugin_size, plugin_args, plugin_weight)
        feat = self.feature_dim
        r = self.rpn_cfg
        self.box_coder = box_coder
        self.coder = (BinBasedCoder(r["loc_scope"], r["loc_bin_size"], r["num_heading_bin"]) if box_coder == "bin"
                      else ResidualCoder(encode_angle_by_sincos=True))
        self.residual = ResidualCoder()
        self.cls_head = class_head(feat, [r["head_dim"]], len(self.classes))
        self.reg_head = mlp_head(feat, [r["head_dim"]], self.coder.code_size)
        c = self.rcnn_cfg
        self.refine = RefineNet(feat, c["local_dim"], c["merge_dim"], c["mlps"], c["head_dims"], norm=head_norm)

    def _stage1(self, points: torch.Tensor):
        feat, plug = self.point_features(points)
        return feat, plug, self.cls_head(feat), self.reg_head(feat)

    def _decode(self, xyz: torch.Tensor, reg: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Stage-1 boxes ``[N, 7]`` of points ``xyz [N, 3]`` from their codes ``reg [N, code]`` and
        classes ``labels [N]`` (which pick the mean size)."""
        return point_boxes(self.coder, xyz, reg, self.mean_sizes[labels])

    @torch.no_grad()
    def proposals(self, xyz: torch.Tensor, cls: torch.Tensor, reg: torch.Tensor):
        """Stage-1 proposals of one frame: ``xyz [N, 3]``, ``cls [N, K]``, ``reg [N, code]`` ->
        ``(boxes [P, 7], scores [P], labels [P])``: each point's box of its best class, top-k and
        rotated NMS over all points (``rpn.proposal_nms: agnostic``) or within each class
        (``per_class``)."""
        r, train = self.rpn_cfg, self.training
        pre, post = r["pre_nms_train" if train else "pre_nms_test"], r["post_nms_train" if train else "post_nms_test"]
        thresh = r["nms_train" if train else "nms_test"]
        score, label = cls.sigmoid().max(-1)
        if r["proposal_nms"] == "agnostic":
            groups = [torch.arange(len(score), device=score.device)]
        else:
            groups = [torch.nonzero(label == k).squeeze(1) for k in range(cls.shape[1])]
        out = []
        for idx in groups:
            top = idx[score[idx].topk(min(pre, len(idx))).indices]
            boxes = self._decode(xyz[top].float(), reg[top].float(), label[top])
            keep = nms_rotated(boxes, score[top].float(), thresh, max_out=post)
            out.append((boxes[keep], score[top][keep], label[top][keep]))
        return tuple(torch.cat(t) for t in zip(*out)) if len(out) > 1 else out[0]

    def pool(self, points: torch.Tensor, feat: torch.Tensor, seg: torch.Tensor, rois: torch.Tensor,
             generator: torch.Generator | None = None):
        """RoI point pooling of one frame: ``points [N, 3+]``, ``feat [N, C]``, ``seg [N]`` (stage-1
        score), ``rois [R, 7]`` -> ``(pooled [R, S, 6 + C] in canonical coordinates, empty [R])``."""
        return pool_roi_points(points[:, :self.in_channels], feat, seg, rois, self.rcnn_cfg, generator)

    # ------------------------------------------------------------------------------- training
    def _train_forward(self, points, gt_boxes, gt_labels) -> dict:
        feat, plug, cls, reg = self._stage1(points)
        margin = self.rpn_cfg["gt_margin"]
        gt_boxes, gt_labels, fg, pcls, pbox = self.point_labels(points, gt_boxes, gt_labels, margin)
        out = rpn_loss(self.coder, self.mean_sizes, self.rpn_cfg, points, cls, reg, fg, pcls, pbox, gt_boxes)
        out["plugin"] = self.plugin_loss(plug, fg, feat)
        out.update(self._rcnn_loss(points, feat.detach(), cls, reg, gt_boxes, gt_labels))
        out["loss"] = out["rpn_cls"] + out["rpn_reg"] + out["rcnn_cls"] + out["rcnn_reg"] + out["plugin"]
        out.update(self.seg_stats(cls.detach().sigmoid().max(-1).values, fg))
        return out

    # ---------------------------------------------------------------------- stage 2, training
    def _rcnn_loss(self, points, feat, cls, reg, gt_boxes, gt_labels) -> dict:
        c = self.rcnn_cfg
        seg = cls.detach().sigmoid().max(-1).values
        batch = []
        for b in range(len(points)):
            boxes, _, labels = self.proposals(points[b, :, :3], cls[b].detach(), reg[b].detach())
            keep = gt_labels[b] >= 0
            gt, gl = gt_boxes[b][keep], gt_labels[b][keep]
            if len(gt):
                boxes = torch.cat([boxes, jitter_boxes(gt, int(c["gt_jitter"]))])
                labels = torch.cat([labels, gl.repeat(int(c["gt_jitter"]))])
            rois, _, iou, matched = sample_rois(boxes, labels, gt, gl, c)
            pooled, empty = self.pool(points[b], feat[b], seg[b], rois)
            batch.append((rois, iou, matched, pooled, empty))
        rois, iou, matched, pooled, empty = (torch.cat(t) for t in zip(*batch))
        rcls, rreg = self.refine(pooled)
        return rcnn_loss(self.residual, c, rcls, rreg, rois, iou, matched, empty)

    # ------------------------------------------------------------------------------ inference
    @torch.no_grad()
    def _detect(self, points: torch.Tensor) -> list[dict]:
        feat, plug, cls, reg = self._stage1(points)
        seg = cls.sigmoid().max(-1).values
        gen = torch.Generator(device=points.device).manual_seed(0)
        frames, pooled_all = [], []
        for b in range(len(points)):
            rois, _, labels = self.proposals(points[b, :, :3], cls[b], reg[b])
            pooled, empty = self.pool(points[b], feat[b], seg[b], rois, gen)
            frames.append((rois, labels, empty))
            pooled_all.append(pooled)
        rcls, rreg = self.refine(torch.cat(pooled_all))
        dse = self.dse_scores(plug)
        out, start = [], 0
        for b, (rois, labels, empty) in enumerate(frames):
            sl = slice(start, start + len(rois))
            start += len(rois)
            out.append(self._postprocess(rois, labels, empty, rcls[sl], rreg[sl]))
            out[-1]["seg_scores"] = seg[b]
            out[-1]["dse_scores"] = dse[b] if dse is not None else None
        return out

    def _postprocess(self, rois, labels, empty, rcls, rreg) -> dict:
        c = self.rcnn_cfg
        anchor = canonical_anchors(rois)
        code = torch.cat([rreg[:, :3], rreg[:, 3:6].clamp(-5.0, 5.0), rreg[:, 6:]], 1).float()  # exp stays finite
        boxes = boxes_from_canonical(self.residual.decode(code, anchor), rois)
        boxes = torch.cat([boxes[:, :3], boxes[:, 3:6].clamp_min(0.05), boxes[:, 6:]], 1)
        scores = rcls.float().sigmoid().masked_fill(empty, 0.0)
        keep = torch.nonzero(scores >= c["score_thresh"]).squeeze(1)
        keep = keep[nms_rotated(boxes[keep], scores[keep], c["nms_thresh"], max_out=int(c["max_detections"]))]
        return {"boxes": boxes[keep], "scores": scores[keep], "labels": labels[keep]}
