"""Losses of the two stages: focal classification and bin-based box regression of stage 1, IoU-
guided confidence and residual box regression (with the corner loss) of stage 2."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ...nn.dse import focal_loss
from ...ops.boxes import box_corners
from .canonical import boxes_to_canonical, canonical_anchors, flip_heading
from .coders import BinBasedCoder, ResidualCoder
from .targets import flat_box_index


def rpn_loss(coder: BinBasedCoder | ResidualCoder, mean_sizes: torch.Tensor, cfg: dict, points, cls, reg, fg, pcls,
             pbox, gt_boxes) -> dict:
    """Stage-1 losses of a batch: ``rpn_cls`` (sigmoid focal loss per class over the points not
    ignored, normalised by the foreground count) and ``rpn_reg`` (:func:`point_reg_loss` on the
    foreground points, times ``reg_weight``).

    Shapes: ``points [B, N, 3+]``, ``cls [B, N, K]``, ``reg [B, N, code]``, ``fg / pcls / pbox
    [B, N]`` (:func:`~.targets.point_targets`), ``gt_boxes``: one ``[M_b, 7]`` per frame,
    ``mean_sizes [K, 3]``."""
    valid = (fg >= 0).to(cls.dtype)
    onehot = F.one_hot(pcls.clamp_min(0), cls.shape[-1]).to(cls.dtype) * (pcls >= 0).unsqueeze(-1)
    per = focal_loss(cls, onehot, cfg["focal_gamma"], cfg["focal_alpha"], reduction="none").sum(-1)
    n_fg = (fg == 1).sum().clamp_min(1)
    rpn_cls = (per * valid).sum() / n_fg
    b, i = torch.nonzero(fg == 1, as_tuple=True)
    if len(b) == 0:
        return {"rpn_cls": rpn_cls, "rpn_reg": reg.sum() * 0.0}
    boxes = torch.cat(gt_boxes)[flat_box_index(pbox, gt_boxes)[b, i]]
    rpn_reg = point_reg_loss(coder, cfg, points[b, i, :3], reg[b, i], boxes, mean_sizes[pcls[b, i]])
    return {"rpn_cls": rpn_cls, "rpn_reg": rpn_reg * cfg["reg_weight"]}


def point_reg_loss(coder: BinBasedCoder | ResidualCoder, cfg: dict, xyz: torch.Tensor, reg: torch.Tensor,
                   boxes: torch.Tensor, mean_size: torch.Tensor) -> torch.Tensor:
    """Stage-1 box loss of foreground points ``xyz [F, 3]`` with codes ``reg [F, code]`` for their
    boxes ``boxes [F, 7]`` (class mean sizes ``mean_size [F, 3]``): the bin-based loss
    (:meth:`BinBasedCoder.loss`, ``size_weight``), or for a :class:`ResidualCoder` the smooth-L1
    summed over the code against a mean-size, yaw-0 box on the point; both with ``cfg["beta"]``."""
    if isinstance(coder, BinBasedCoder):
        targets = coder.encode(xyz, boxes, mean_size)
        return coder.loss(reg, targets, size_weight=cfg["size_weight"], beta=cfg["beta"])["loss"]
    target = coder.encode(boxes, coder.anchors_from_points(xyz, mean_size))
    return F.smooth_l1_loss(reg, target.to(reg.dtype), beta=cfg["beta"], reduction="none").sum(1).mean()


def rcnn_loss(residual: ResidualCoder, cfg: dict, rcls, rreg, rois, iou, matched, empty) -> dict:
    """Stage-2 losses of the sampled RoIs ``[R, 7]``: ``rcnn_cls`` (binary cross-entropy against
    the IoU mapped linearly from ``[cls_bg_thresh, cls_fg_thresh]`` to [0, 1]) and ``rcnn_reg``
    (:func:`refine_reg_loss` on the RoIs with IoU >= ``reg_fg_thresh``); empty RoIs are left out.

    Shapes: ``rcls [R]``, ``rreg [R, 7]``, ``iou [R]``, ``matched [R, 7]``, ``empty [R]``."""
    ok = ~empty
    soft = ((iou - cfg["cls_bg_thresh"]) / (cfg["cls_fg_thresh"] - cfg["cls_bg_thresh"])).clamp(0, 1)
    rcnn_cls = F.binary_cross_entropy_with_logits(rcls[ok], soft[ok]) if ok.any() else rcls.sum() * 0.0
    fg = ok & (iou >= cfg["reg_fg_thresh"])
    if not fg.any():
        return {"rcnn_cls": rcnn_cls, "rcnn_reg": rreg.sum() * 0.0}
    return {"rcnn_cls": rcnn_cls, "rcnn_reg": refine_reg_loss(residual, cfg, rreg[fg], rois[fg], matched[fg])}


def refine_reg_loss(residual: ResidualCoder, cfg: dict, code: torch.Tensor, rois: torch.Tensor,
                    gt: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 (``cfg["beta"]``) on the residual code ``[R, 7]`` against the RoI ``[R, 7]`` in its
    canonical frame (the target's heading folded to within 90 degrees of the RoI's), plus the
    corner loss (``cfg["corner_weight"]``) to the nearer of the box and its 180-degree rotation."""
    local = boxes_to_canonical(gt, rois)
    local = torch.cat([local[:, :6], flip_heading(local[:, 6:])], 1)
    anchor = canonical_anchors(rois)
    target = residual.encode(local, anchor)
    loss = F.smooth_l1_loss(code, target, beta=cfg["beta"], reduction="none").sum(1).mean()
    if cfg["corner_weight"] > 0:
        loss = loss + cfg["corner_weight"] * corner_loss(residual.decode(code, anchor), local, symmetric=True)
    return loss


def corner_loss(pred: torch.Tensor, gt: torch.Tensor, symmetric: bool = False) -> torch.Tensor:
    """Mean smooth-L1 (beta 1) of the distances between the eight corners of ``pred`` and ``gt``
    boxes ``[F, 7]``; ``symmetric``: to the nearer of ``gt`` and its half turn, corner by corner
    (a heading known modulo pi), else to ``gt`` (the heading regressed in full)."""
    pc = box_corners(pred)
    d = (pc - box_corners(gt)).norm(dim=-1)
    if symmetric:
        turned = torch.cat([gt[:, :6], gt[:, 6:] + math.pi], 1)
        d = torch.minimum(d, (pc - box_corners(turned)).norm(dim=-1))
    return F.smooth_l1_loss(d, torch.zeros_like(d), beta=1.0)
