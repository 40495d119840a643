"""PointRCNN-style two-stage point-based 3D detector, pure PyTorch, with PointeNet as a plug-in.

Shi et al., "PointRCNN: 3D Object Proposal Generation and Detection from Point Cloud" (CVPR 2019),
as the PointeNet paper uses it (§4, Tab. 4 and 7), rebuilt from our ops:

1. **Backbone** (:class:`PointNet2Backbone`): PointNet++ with multi-scale grouping, four
   set-abstraction levels (FPS, radius-limited kNN grouping, shared MLP, max-pool) and feature
   propagation back to every input point: ``[B, N, C_b]``.
2. **Plug-in** (``plugin: mge | mge_dse | mge_dse_nod``): a
   :class:`~pointenet.models.scene.PointeNetPlugin` on the same points; its ``features`` are
   concatenated to the backbone's, row by row, before both stages, and its DSE loss is added.
3. **Stage 1** (proposals): per point, class logits (sigmoid focal loss, one per class; the
   foreground score is the largest) and a bin-based box
   (:class:`~pointenet.ops.boxes.BinBasedCoder`, the class's mean size); the boxes of the best
   scoring points go through rotated NMS to a fixed number of proposals.
4. **Stage 2** (refinement): points inside each enlarged proposal are pooled with their features,
   reflectance, stage-1 score and depth, transformed into the proposal's canonical frame (origin
   at its centre, x along its heading), and a small PointNet regresses a residual box
   (:class:`~pointenet.ops.boxes.ResidualCoder` against the proposal) and a confidence trained to
   the proposal's 3D IoU with its ground truth.

Multi-class: Car, Pedestrian and Cyclist share one network; stage 1 has one logit per class, the
arg-max class picks the mean size of the box coder, and a proposal keeps its class in stage 2.

``forward(points [B, N, 3 + extra])`` in eval mode returns one dict per frame: ``boxes [K, 7]``
(LiDAR frame, (x, y, z centre, l, w, h, yaw)), ``scores [K]``, ``labels [K]`` (index into
``classes``), and the per-point ``seg_scores [N]`` (stage 1) and ``dse_scores [N]`` (the plug-in's
DSE foreground probability, or None). In training mode, ``forward(points, gt_boxes, gt_labels)``
(one ``[M_b, 7]`` / ``[M_b]`` tensor per frame; label -1 marks objects of other types, ignored)
returns a dict of scalar losses (``loss`` the total) and ``seg_correct`` / ``seg_count`` (stage-1
point accuracy). Joint end-to-end training; as in OpenPCDet, stage 2 sees detached proposals
and features, and the ground-truth boxes, jittered, are added to its proposals while training.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from ..nn.dse import focal_loss
from ..nn.layers import LinearBN
from ..ops import farthest_point_sample, gather, knn, three_nn_interpolate
from ..ops.boxes import (BinBasedCoder, ResidualCoder, box_corners, enlarge_boxes, iou_3d,
                         limit_period, nms_rotated, points_in_boxes, points_in_boxes_index)
from .registry import register_model
from .scene import PointeNetPlugin

CLASSES = ("Car", "Pedestrian", "Cyclist")
#: Mean (l, w, h) per class, metres (KITTI's, as OpenPCDet's PointRCNN).
MEAN_SIZES = {"Car": (3.9, 1.6, 1.56), "Pedestrian": (0.8, 0.6, 1.73), "Cyclist": (1.76, 0.6, 1.73)}
PLUGINS = ("none", "mge", "mge_dse", "mge_dse_nod")

#: PointRCNN's backbone (16,384 input points).
KITTI_BACKBONE = dict(
    npoints=(4096, 1024, 256, 64),
    radii=((0.1, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0)),
    nsamples=((16, 32), (16, 32), (16, 32), (16, 32)),
    mlps=(((16, 16, 32), (32, 32, 64)), ((64, 64, 128), (64, 96, 128)),
          ((128, 196, 256), (128, 196, 256)), ((256, 256, 512), (256, 384, 512))),
    fp_mlps=((128, 128), (256, 256), (512, 512), (512, 512)))
#: Defaults of stage 1 (``rpn``) and stage 2 (``rcnn``); PointRCNN / OpenPCDet values.
RPN_DEFAULTS = dict(head_dim=128, loc_scope=3.0, loc_bin_size=0.5, num_heading_bin=12, gt_margin=0.2,
                    pre_nms_train=9000, post_nms_train=512, pre_nms_test=9000, post_nms_test=100,
                    nms_train=0.8, nms_test=0.85, focal_alpha=0.25, focal_gamma=2.0, size_weight=3.0,
                    reg_weight=1.0)
RCNN_DEFAULTS = dict(pool_margin=1.0, num_points=512, local_dim=128, merge_dim=128, mlps=(128, 256, 512),
                     head_dims=(256, 256), roi_per_image=128, fg_ratio=0.5, reg_fg_thresh=0.55,
                     cls_fg_thresh=0.6, cls_bg_thresh=0.45, gt_jitter=4, depth_norm=70.0, score_thresh=0.1,
                     nms_thresh=0.1, max_detections=100, corner_weight=1.0, beta=1.0 / 9.0)


def _mlp(dims) -> nn.Sequential:
    """Shared MLP ``dims[0] -> ... -> dims[-1]`` of linear + BN + ReLU layers (channels-last)."""
    return nn.Sequential(*[LinearBN(a, b) for a, b in zip(dims[:-1], dims[1:])])


def _head(in_dim: int, hidden, out_dim: int) -> nn.Sequential:
    """``in_dim -> hidden... (linear + BN + ReLU) -> out_dim`` (plain linear)."""
    dims = [in_dim, *hidden]
    return nn.Sequential(*[LinearBN(a, b) for a, b in zip(dims[:-1], dims[1:])], nn.Linear(dims[-1], out_dim))


# --------------------------------------------------------------------------------------------
# backbone


def ball_query(d2: torch.Tensor, idx: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Radius-limited kNN grouping: of each centre's nearest neighbours (``d2, idx [B, S, >=k]``,
    ascending), the first ``k``, those farther than ``radius`` replaced by the nearest one (as
    ball query pads with its first hit). Returns ``[B, S, k]`` int64."""
    nbr = idx[..., :k]
    return torch.where(d2[..., :k] > radius * radius, nbr[..., :1], nbr)


class SetAbstraction(nn.Module):
    """One multi-scale set-abstraction level: FPS to ``npoint`` centres, per scale a radius-limited
    kNN group of ``nsample`` points (offsets divided by the radius, concatenated with the
    neighbours' features), shared MLP, max-pool; the scales' outputs concatenated.

    Shapes: ``xyz [B, N, 3]``, ``feat [B, N, C] | None`` -> ``(xyz [B, npoint, 3], [B, npoint, out_dim])``.
    """

    def __init__(self, in_dim: int, npoint: int, radii, nsamples, mlps):
        super().__init__()
        if not len(radii) == len(nsamples) == len(mlps):
            raise ValueError("a set-abstraction level needs as many radii, nsamples and mlps (one per scale)")
        self.npoint, self.radii, self.nsamples = int(npoint), [float(r) for r in radii], [int(k) for k in nsamples]
        self.mlps = nn.ModuleList(_mlp([in_dim + 3, *m]) for m in mlps)
        self.out_dim = sum(m[-1] for m in mlps)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None):
        if xyz.shape[1] < max(self.npoint, max(self.nsamples)):
            raise ValueError(f"too few points for this backbone: a level samples {self.npoint} centres with "
                             f"{max(self.nsamples)} neighbours from {xyz.shape[1]} points")
        centres = gather(xyz, farthest_point_sample(xyz, self.npoint))
        d2, idx = knn(centres, xyz, max(self.nsamples))
        outs = []
        for r, k, mlp in zip(self.radii, self.nsamples, self.mlps):
            nbr = ball_query(d2, idx, r, k)
            x = (gather(xyz, nbr) - centres.unsqueeze(2)) / r
            if feat is not None:
                x = torch.cat([x, gather(feat, nbr)], -1)
            outs.append(mlp(x).max(2).values)
        return centres, torch.cat(outs, -1)


class Propagation(nn.Module):
    """PointNet++ feature propagation: 3-NN inverse-distance interpolation from the coarser level,
    concatenation with the finer level's features, shared MLP.
    Shapes: ``(xyz [B, N, 3], skip [B, N, C_s] | None, src_xyz [B, S, 3], src [B, S, C])`` ->
    ``[B, N, dims[-1]]``."""

    def __init__(self, in_dim: int, dims):
        super().__init__()
        self.mlp = _mlp([in_dim, *dims])

    def forward(self, xyz, skip, src_xyz, src):
        up = three_nn_interpolate(xyz, src_xyz, src)
        return self.mlp(up if skip is None else torch.cat([skip, up], -1))


class PointNet2Backbone(nn.Module):
    """PointNet++ multi-scale backbone: set-abstraction levels down, feature propagation back up to
    every input point. ``points [B, N, 3 + C_in]`` -> ``features [B, N, out_dim]``."""

    def __init__(self, in_channels: int = 4, npoints=KITTI_BACKBONE["npoints"], radii=KITTI_BACKBONE["radii"],
                 nsamples=KITTI_BACKBONE["nsamples"], mlps=KITTI_BACKBONE["mlps"],
                 fp_mlps=KITTI_BACKBONE["fp_mlps"]):
        super().__init__()
        if not len(npoints) == len(radii) == len(nsamples) == len(mlps) == len(fp_mlps):
            raise ValueError("backbone npoints, radii, nsamples, mlps and fp_mlps need one entry per level")
        self.extra = in_channels - 3
        dims = [self.extra]
        self.levels = nn.ModuleList()
        for n, r, k, m in zip(npoints, radii, nsamples, mlps):
            self.levels.append(SetAbstraction(dims[-1], n, r, k, m))
            dims.append(self.levels[-1].out_dim)
        self.fps = nn.ModuleList()
        for i in reversed(range(len(fp_mlps))):   # coarsest first
            up = dims[i + 1] if i == len(fp_mlps) - 1 else fp_mlps[i + 1][-1]
            self.fps.append(Propagation(up + dims[i], fp_mlps[i]))
        self.out_dim = fp_mlps[0][-1]
        self.min_points = max(max(npoints[0], max(nsamples[0])), 1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz = points[..., :3].contiguous()
        feat = points[..., 3:3 + self.extra] if self.extra > 0 else None
        levels = [(xyz, feat)]
        for sa in self.levels:
            levels.append(sa(*levels[-1]))
        x = levels[-1][1]
        for j, fp in enumerate(self.fps):
            (fine_xyz, skip), coarse_xyz = levels[-2 - j], levels[-1 - j][0]
            x = fp(fine_xyz, skip, coarse_xyz, x)
        return x


# --------------------------------------------------------------------------------------------
# geometry of the two stages


def canonical_transform(points: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Points in each RoI's canonical frame: origin at the box centre, x along its heading, z up.

    ``local = R_z(-yaw) (p - centre)``. Shapes: ``points [..., P, 3+]``, ``rois [..., 7]`` ->
    ``[..., P, 3]``."""
    rel = points[..., :3] - rois[..., None, :3]
    c, s = torch.cos(rois[..., 6:7]), torch.sin(rois[..., 6:7])
    x, y = rel[..., 0] * c + rel[..., 1] * s, rel[..., 1] * c - rel[..., 0] * s
    return torch.stack([x, y, rel[..., 2]], -1)


def boxes_to_canonical(boxes: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Boxes ``[R, 7]`` expressed in the frames of ``rois [R, 7]`` (yaw relative, in [-pi, pi))."""
    centre = canonical_transform(boxes[:, None, :3], rois)[:, 0]
    return torch.cat([centre, boxes[:, 3:6], limit_period(boxes[:, 6:7] - rois[:, 6:7])], 1)


def boxes_from_canonical(local: torch.Tensor, rois: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`boxes_to_canonical`: ``local [R, 7]`` in the frames of ``rois [R, 7]`` -> LiDAR."""
    c, s = torch.cos(rois[:, 6]), torch.sin(rois[:, 6])
    x = local[:, 0] * c - local[:, 1] * s + rois[:, 0]
    y = local[:, 0] * s + local[:, 1] * c + rois[:, 1]
    z = local[:, 2] + rois[:, 2]
    return torch.cat([torch.stack([x, y, z], 1), local[:, 3:6], limit_period(local[:, 6:7] + rois[:, 6:7])], 1)


def point_targets(xyz: torch.Tensor, gt_boxes: torch.Tensor, gt_labels: torch.Tensor, margin: float = 0.2):
    """Stage-1 targets of one frame.

    A point inside a box of a detected class (label >= 0) is foreground; a point in the ``margin``
    (metres added to l, w, h) around such a box, or inside a box of another type (label -1, e.g.
    Van), is ignored; every other point is background. Overlapping boxes: the lowest index wins.

    Shapes: ``xyz [N, 3+]``, ``gt_boxes [M, 7]``, ``gt_labels [M]`` -> ``(fg [N] int64 1 / 0 / -1,
    cls [N] int64 class or -1, box_index [N] int64 index into gt_boxes or -1)``.
    """
    N = xyz.shape[0]
    fg = torch.zeros(N, dtype=torch.long, device=xyz.device)
    none = torch.full((N,), -1, dtype=torch.long, device=xyz.device)
    if gt_boxes.shape[0] == 0:
        return fg, none, none
    gt_boxes = gt_boxes.to(xyz.dtype)
    target = gt_labels >= 0
    tidx = torch.nonzero(target).squeeze(1)
    inside = points_in_boxes_index(xyz, gt_boxes[tidx])
    box_index = torch.where(inside >= 0, tidx[inside.clamp_min(0)], none) if len(tidx) else none
    near = points_in_boxes_index(xyz, enlarge_boxes(gt_boxes[tidx], margin)) >= 0 if len(tidx) else none >= 0
    other = points_in_boxes_index(xyz, gt_boxes[~target]) >= 0 if (~target).any() else none >= 0
    fg = torch.where(near | other, -1, fg)
    fg = torch.where(box_index >= 0, 1, fg)
    cls = torch.where(box_index >= 0, gt_labels[box_index.clamp_min(0)], none)
    return fg, cls, box_index


def sample_roi_points(mask: torch.Tensor, num: int, generator: torch.Generator | None = None):
    """``num`` point indices per RoI from ``mask [N, R]`` (point inside RoI): a random subset when
    more are inside, all of them repeated cyclically when fewer.

    Returns ``(idx [R, num] int64, empty [R] bool)``; an empty RoI gets arbitrary indices."""
    N, R = mask.shape
    keys = torch.rand(N, R, generator=generator, device=mask.device) + mask.float()   # inside first
    k = min(num, N)
    top = keys.topk(k, dim=0).indices.T                                                 # [R, k]
    count = mask.sum(0)
    slot = torch.arange(num, device=mask.device) % count.clamp(1, k).unsqueeze(1)
    return top.gather(1, slot), count == 0


def _flip_heading(yaw: torch.Tensor) -> torch.Tensor:
    """Relative headings folded into [-pi/2, pi/2) (a box and its pi-rotation are the same box)."""
    return limit_period(yaw, 0.5, math.pi)


# --------------------------------------------------------------------------------------------
# stage 2 network


class RefineNet(nn.Module):
    """Stage-2 PointNet on the pooled points of each RoI.

    The 6 local channels (canonical xyz, reflectance, stage-1 score, depth) go through an MLP to
    ``local_dim``, are concatenated with the point features and merged to ``merge_dim``; a shared MLP
    (``mlps``) and a max-pool over the points give the RoI feature; two heads output the confidence
    logit and the residual box code.

    Shapes: ``[R, S, 6 + feat_dim]`` -> ``(cls [R], reg [R, code_size])``.
    """

    def __init__(self, feat_dim: int, local_dim: int, merge_dim: int, mlps, head_dims, code_size: int = 7):
        super().__init__()
        self.local = _mlp([6, local_dim, local_dim])
        self.merge = LinearBN(local_dim + feat_dim, merge_dim)
        self.point = _mlp([merge_dim, *mlps])
        self.cls = _head(mlps[-1], head_dims, 1)
        self.reg = _head(mlps[-1], head_dims, code_size)
        self.feat_dim = feat_dim

    def forward(self, x: torch.Tensor):
        x = self.merge(torch.cat([self.local(x[..., :6]), x[..., 6:]], -1))
        g = self.point(x).max(1).values
        return self.cls(g).squeeze(-1), self.reg(g)


# --------------------------------------------------------------------------------------------
# the detector


def _merged(defaults: dict, given: dict | None, what: str) -> dict:
    cfg = copy.deepcopy(defaults)
    unknown = sorted(set(given or {}) - set(cfg))
    if unknown:
        raise ValueError(f"unknown {what} option(s) {unknown}; known: {sorted(cfg)}")
    cfg.update(given or {})
    return cfg


@register_model("pointrcnn")
class PointRCNN(nn.Module):
    """PointRCNN-style detector (see the module docstring).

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
        rpn, rcnn: stage options (:data:`RPN_DEFAULTS`, :data:`RCNN_DEFAULTS`).
    """

    def __init__(self, classes=CLASSES, mean_sizes: dict | None = None, in_channels: int = 4,
                 num_points: int = 16384, backbone: dict | None = None, plugin: str = "none",
                 plugin_size: str = "kitti", plugin_args: dict | None = None, plugin_weight: float = 1.0,
                 rpn: dict | None = None, rcnn: dict | None = None):
        super().__init__()
        if plugin not in PLUGINS:
            raise ValueError(f"unknown plugin {plugin!r}; choose one of {PLUGINS}")
        self.classes, self.in_channels, self.num_points = list(classes), int(in_channels), int(num_points)
        sizes = dict(MEAN_SIZES, **(mean_sizes or {}))
        missing = [c for c in self.classes if c not in sizes]
        if missing:
            raise ValueError(f"no mean size for class(es) {missing}; give mean_sizes")
        self.register_buffer("mean_sizes", torch.tensor([sizes[c] for c in self.classes], dtype=torch.float32))
        self.rpn_cfg, self.rcnn_cfg = _merged(RPN_DEFAULTS, rpn, "rpn"), _merged(RCNN_DEFAULTS, rcnn, "rcnn")
        self.backbone = PointNet2Backbone(in_channels, **_merged(KITTI_BACKBONE, backbone, "backbone"))
        self.plugin_name, self.plugin_weight = plugin, float(plugin_weight)
        self.plugin = None
        if plugin != "none":
            self.plugin = PointeNetPlugin(plugin, size=plugin_size, in_channels=in_channels, **(plugin_args or {}))
        feat = self.feature_dim
        r = self.rpn_cfg
        self.coder = BinBasedCoder(r["loc_scope"], r["loc_bin_size"], r["num_heading_bin"])
        self.residual = ResidualCoder()
        self.cls_head = _head(feat, [r["head_dim"]], len(self.classes))
        nn.init.constant_(self.cls_head[-1].bias, -math.log(99.0))   # focal-loss prior 0.01
        self.reg_head = _head(feat, [r["head_dim"]], self.coder.code_size)
        c = self.rcnn_cfg
        self.refine = RefineNet(feat, c["local_dim"], c["merge_dim"], c["mlps"], c["head_dims"])

    @property
    def feature_dim(self) -> int:
        """Channels of the per-point features both stages see (backbone + plug-in)."""
        return self.backbone.out_dim + (self.plugin.out_channels if self.plugin is not None else 0)

    def min_points(self) -> int:
        n = self.backbone.min_points
        return max(n, self.plugin.min_points()) if self.plugin is not None else n

    # ---------------------------------------------------------------- shared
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

    def _stage1(self, points: torch.Tensor):
        feat, plug = self.point_features(points)
        return feat, plug, self.cls_head(feat), self.reg_head(feat)

    def _decode(self, xyz: torch.Tensor, reg: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        boxes = self.coder.decode(xyz, reg, self.mean_sizes[labels])
        return torch.cat([boxes[:, :3], boxes[:, 3:6].clamp_min(0.1), boxes[:, 6:]], 1)

    @torch.no_grad()
    def proposals(self, xyz: torch.Tensor, cls: torch.Tensor, reg: torch.Tensor):
        """Stage-1 proposals of one frame: ``xyz [N, 3]``, ``cls [N, K]``, ``reg [N, code]`` ->
        ``(boxes [P, 7], scores [P], labels [P])`` after top-k and rotated NMS."""
        r, train = self.rpn_cfg, self.training
        score, label = cls.sigmoid().max(-1)
        top = score.topk(min(r["pre_nms_train" if train else "pre_nms_test"], len(score))).indices
        boxes = self._decode(xyz[top].float(), reg[top].float(), label[top])
        keep = nms_rotated(boxes, score[top].float(), r["nms_train" if train else "nms_test"],
                           max_out=r["post_nms_train" if train else "post_nms_test"])
        return boxes[keep], score[top][keep], label[top][keep]

    def pool(self, points: torch.Tensor, feat: torch.Tensor, seg: torch.Tensor, rois: torch.Tensor,
             generator: torch.Generator | None = None):
        """RoI point pooling of one frame: ``points [N, 3+]``, ``feat [N, C]``, ``seg [N]`` (stage-1
        score), ``rois [R, 7]`` -> ``(pooled [R, S, 6 + C] in canonical coordinates, empty [R])``."""
        c = self.rcnn_cfg
        mask = points_in_boxes(points[:, :3], enlarge_boxes(rois.detach(), c["pool_margin"]))
        idx, empty = sample_roi_points(mask, c["num_points"], generator)
        refl = points[:, 3:4] if self.in_channels > 3 else points.new_zeros(len(points), 1)
        depth = points[:, :3].norm(dim=1, keepdim=True) / c["depth_norm"] - 0.5
        extra = torch.cat([refl, seg.unsqueeze(1), depth, feat], 1)[idx]              # [R, S, 3 + C]
        local = canonical_transform(points[idx][..., :3], rois.detach())               # [R, S, 3]
        pooled = torch.cat([local, extra], -1)
        return pooled.masked_fill(empty[:, None, None], 0.0), empty

    # ---------------------------------------------------------------- forward
    def forward(self, points: torch.Tensor, gt_boxes=None, gt_labels=None):
        if self.training:
            if gt_boxes is None or gt_labels is None:
                raise ValueError("PointRCNN in training mode needs gt_boxes and gt_labels (one tensor per frame)")
            return self._train_forward(points, list(gt_boxes), list(gt_labels))
        return self._detect(points)

    def _train_forward(self, points, gt_boxes, gt_labels) -> dict:
        feat, plug, cls, reg = self._stage1(points)
        dev = points.device
        gt_boxes = [g.to(dev, points.dtype).reshape(-1, 7) for g in gt_boxes]
        gt_labels = [g.to(dev).long().reshape(-1) for g in gt_labels]
        tg = [point_targets(points[b, :, :3], gt_boxes[b], gt_labels[b], self.rpn_cfg["gt_margin"])
              for b in range(len(points))]
        fg, pcls, pbox = (torch.stack(t) for t in zip(*tg))
        out = self._rpn_loss(points, cls, reg, fg, pcls, pbox, gt_boxes)
        out["plugin"] = (self.plugin.loss(plug, fg) * self.plugin_weight if self.plugin is not None
                         else feat.new_zeros(()))
        out.update(self._rcnn_loss(points, feat.detach(), cls, reg, gt_boxes, gt_labels))
        out["loss"] = out["rpn_cls"] + out["rpn_reg"] + out["rcnn_cls"] + out["rcnn_reg"] + out["plugin"]
        with torch.no_grad():
            pred = (cls.sigmoid().max(-1).values > 0.5).long()
            valid = fg >= 0
            out["seg_correct"] = int(((pred == fg) & valid).sum())
            out["seg_count"] = int(valid.sum())
        return out

    def _rpn_loss(self, points, cls, reg, fg, pcls, pbox, gt_boxes) -> dict:
        r = self.rpn_cfg
        valid = (fg >= 0).to(cls.dtype)
        onehot = F.one_hot(pcls.clamp_min(0), len(self.classes)).to(cls.dtype) * (pcls >= 0).unsqueeze(-1)
        per = focal_loss(cls, onehot, r["focal_gamma"], r["focal_alpha"], reduction="none").sum(-1)
        n_fg = (fg == 1).sum().clamp_min(1)
        rpn_cls = (per * valid).sum() / n_fg
        b, i = torch.nonzero(fg == 1, as_tuple=True)
        if len(b) == 0:
            return {"rpn_cls": rpn_cls, "rpn_reg": reg.sum() * 0.0}
        boxes = torch.cat(gt_boxes)[self._flat_box_index(pbox, gt_boxes)[b, i]]
        targets = self.coder.encode(points[b, i, :3], boxes, self.mean_sizes[pcls[b, i]])
        rpn_reg = self.coder.loss(reg[b, i], targets, size_weight=r["size_weight"])["loss"] * r["reg_weight"]
        return {"rpn_cls": rpn_cls, "rpn_reg": rpn_reg}

    @staticmethod
    def _flat_box_index(pbox: torch.Tensor, gt_boxes) -> torch.Tensor:
        """Per-frame box indices ``[B, N]`` -> indices into ``torch.cat(gt_boxes)``."""
        offsets = torch.tensor([0] + [len(g) for g in gt_boxes[:-1]], device=pbox.device).cumsum(0)
        return pbox + offsets.unsqueeze(1)

    # ---------------------------------------------------------------- stage 2, training
    def _jitter(self, boxes: torch.Tensor) -> torch.Tensor:
        """``gt_jitter`` noisy copies of each box ``[M, 7]`` -> ``[M * gt_jitter, 7]``."""
        n = int(self.rcnn_cfg["gt_jitter"])
        b = boxes.repeat(n, 1)
        noise = torch.randn_like(b)
        centre = b[:, :3] + noise[:, :3] * 0.1 * b[:, 3:6]
        size = b[:, 3:6] * torch.exp(0.05 * noise[:, 3:6])
        return torch.cat([centre, size, b[:, 6:] + 0.1 * noise[:, 6:]], 1)

    def _sample_rois(self, rois, roi_labels, gt, gt_labels):
        """Stage-2 training RoIs of one frame: ``(rois [n, 7], labels [n], iou [n], matched gt [n, 7])``,
        ``n = roi_per_image``, at most ``fg_ratio`` of them with IoU >= ``reg_fg_thresh``."""
        c = self.rcnn_cfg
        n, dev = int(c["roi_per_image"]), rois.device
        if len(gt):
            iou = iou_3d(rois, gt).to(rois.dtype)
            iou = torch.where(roi_labels[:, None] == gt_labels[None, :], iou, torch.zeros_like(iou))
            best, assign = iou.max(1)
        else:
            best = rois.new_zeros(len(rois))
            assign = torch.zeros(len(rois), dtype=torch.long, device=dev)
        is_fg = best >= c["reg_fg_thresh"]
        fg_idx, bg_idx = torch.nonzero(is_fg).squeeze(1), torch.nonzero(~is_fg).squeeze(1)
        n_fg = min(len(fg_idx), int(round(n * c["fg_ratio"])))
        if len(bg_idx) == 0:
            n_fg = min(len(fg_idx), n)
        pick_fg = fg_idx[torch.randperm(len(fg_idx), device=dev)[:n_fg]]
        rest = bg_idx if len(bg_idx) else fg_idx
        if len(rest) >= n - n_fg:
            pick_bg = rest[torch.randperm(len(rest), device=dev)[:n - n_fg]]
        else:
            pick_bg = rest[torch.randint(len(rest), (n - n_fg,), device=dev)]
        pick = torch.cat([pick_fg, pick_bg])
        matched = gt[assign[pick]] if len(gt) else rois[pick]
        return rois[pick], roi_labels[pick], best[pick], matched

    def _rcnn_loss(self, points, feat, cls, reg, gt_boxes, gt_labels) -> dict:
        c = self.rcnn_cfg
        seg = cls.detach().sigmoid().max(-1).values
        batch = []
        for b in range(len(points)):
            boxes, _, labels = self.proposals(points[b, :, :3], cls[b].detach(), reg[b].detach())
            keep = gt_labels[b] >= 0
            gt, gl = gt_boxes[b][keep], gt_labels[b][keep]
            if len(gt):
                boxes = torch.cat([boxes, self._jitter(gt)])
                labels = torch.cat([labels, gl.repeat(int(c["gt_jitter"]))])
            rois, _, iou, matched = self._sample_rois(boxes, labels, gt, gl)
            pooled, empty = self.pool(points[b], feat[b], seg[b], rois)
            batch.append((rois, iou, matched, pooled, empty))
        rois, iou, matched, pooled, empty = (torch.cat(t) for t in zip(*batch))
        rcls, rreg = self.refine(pooled)
        ok = ~empty
        soft = ((iou - c["cls_bg_thresh"]) / (c["cls_fg_thresh"] - c["cls_bg_thresh"])).clamp(0, 1)
        rcnn_cls = F.binary_cross_entropy_with_logits(rcls[ok], soft[ok]) if ok.any() else rcls.sum() * 0.0
        fg = ok & (iou >= c["reg_fg_thresh"])
        if not fg.any():
            return {"rcnn_cls": rcnn_cls, "rcnn_reg": rreg.sum() * 0.0}
        return {"rcnn_cls": rcnn_cls, "rcnn_reg": self._refine_reg_loss(rreg[fg], rois[fg], matched[fg])}

    def _refine_reg_loss(self, code: torch.Tensor, rois: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
        """Smooth-L1 on the residual code against the RoI in its canonical frame (the target's
        heading folded to within 90 degrees of the RoI's), plus the corner loss."""
        c = self.rcnn_cfg
        local = boxes_to_canonical(gt, rois)
        local = torch.cat([local[:, :6], _flip_heading(local[:, 6:])], 1)
        anchor = torch.cat([torch.zeros_like(rois[:, :3]), rois[:, 3:6], torch.zeros_like(rois[:, 6:])], 1)
        target = self.residual.encode(local, anchor)
        loss = F.smooth_l1_loss(code, target, beta=c["beta"], reduction="none").sum(1).mean()
        if c["corner_weight"] > 0:
            pred = self.residual.decode(code, anchor)
            pc, gc = box_corners(pred), box_corners(local)
            flipped = box_corners(torch.cat([local[:, :6], local[:, 6:] + math.pi], 1))
            d = torch.minimum((pc - gc).norm(dim=-1), (pc - flipped).norm(dim=-1))
            loss = loss + c["corner_weight"] * F.smooth_l1_loss(d, torch.zeros_like(d), beta=1.0).mean()
        return loss

    # ---------------------------------------------------------------- inference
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
        dse = plug["dse"].prob if plug is not None and plug.get("dse") is not None else None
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
        anchor = torch.cat([torch.zeros_like(rois[:, :3]), rois[:, 3:6], torch.zeros_like(rois[:, 6:])], 1)
        code = torch.cat([rreg[:, :3], rreg[:, 3:6].clamp(-5.0, 5.0), rreg[:, 6:]], 1).float()  # exp stays finite
        boxes = boxes_from_canonical(self.residual.decode(code, anchor), rois)
        boxes = torch.cat([boxes[:, :3], boxes[:, 3:6].clamp_min(0.05), boxes[:, 6:]], 1)
        scores = rcls.float().sigmoid().masked_fill(empty, 0.0)
        keep = torch.nonzero(scores >= c["score_thresh"]).squeeze(1)
        keep = keep[nms_rotated(boxes[keep], scores[keep], c["nms_thresh"], max_out=int(c["max_detections"]))]
        return {"boxes": boxes[keep], "scores": scores[keep], "labels": labels[keep]}

    # ---------------------------------------------------------------- for `pointenet info`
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
