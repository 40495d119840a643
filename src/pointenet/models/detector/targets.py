"""Training targets of the two stages: per-point labels for stage 1, sampled and matched RoIs
for stage 2."""

from __future__ import annotations

import torch

from ...ops.boxes import enlarge_boxes, iou_3d, points_in_boxes_index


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


def flat_box_index(pbox: torch.Tensor, gt_boxes) -> torch.Tensor:
    """Per-frame box indices ``[B, N]`` -> indices into ``torch.cat(gt_boxes)``."""
    offsets = torch.tensor([0] + [len(g) for g in gt_boxes[:-1]], device=pbox.device).cumsum(0)
    return pbox + offsets.unsqueeze(1)


def jitter_boxes(boxes: torch.Tensor, n: int) -> torch.Tensor:
    """``n`` noisy copies of each box ``[M, 7]`` -> ``[M * n, 7]``, drawn from the global generator.

    Centre noise in the box's own frame: 0.1 of its length along its heading, 0.1 of its width
    across it, 0.1 of its height along z (rotated by the yaw into the LiDAR frame); log-size noise
    0.05, yaw noise 0.1 rad."""
    b = boxes.repeat(n, 1)
    noise = torch.randn_like(b)
    local = noise[:, :3] * 0.1 * b[:, 3:6]                       # (along l, along w, along h)
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    shift = torch.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]], 1)
    centre = b[:, :3] + shift
    size = b[:, 3:6] * torch.exp(0.05 * noise[:, 3:6])
    return torch.cat([centre, size, b[:, 6:] + 0.1 * noise[:, 6:]], 1)


def _best_match(rois, roi_labels, gt, gt_labels):
    """Per RoI ``[R, 7]``, the highest 3D IoU with a ground truth of its class and that box's index."""
    if not len(gt):
        return rois.new_zeros(len(rois)), torch.zeros(len(rois), dtype=torch.long, device=rois.device)
    iou = iou_3d(rois, gt).to(rois.dtype)
    iou = torch.where(roi_labels[:, None] == gt_labels[None, :], iou, torch.zeros_like(iou))
    return iou.max(1)


def sample_rois(rois, roi_labels, gt, gt_labels, cfg: dict):
    """Stage-2 training RoIs of one frame: ``(rois [n, 7], labels [n], iou [n], matched gt [n, 7])``,
    ``n = cfg["roi_per_image"]``, at most ``fg_ratio`` of them with IoU >= ``reg_fg_thresh``."""
    n, dev = int(cfg["roi_per_image"]), rois.device
    best, assign = _best_match(rois, roi_labels, gt, gt_labels)
    is_fg = best >= cfg["reg_fg_thresh"]
    fg_idx, bg_idx = torch.nonzero(is_fg).squeeze(1), torch.nonzero(~is_fg).squeeze(1)
    n_fg = min(len(fg_idx), int(round(n * cfg["fg_ratio"])))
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
