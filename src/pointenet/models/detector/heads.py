"""Stage 2 of the detector: the points of each RoI pooled in its canonical frame, and the small
PointNet that scores and refines it."""

from __future__ import annotations

import torch
from torch import nn

from ...ops.boxes import enlarge_boxes, points_in_boxes
from .blocks import linear_act, mlp_head, shared_mlp
from .canonical import canonical_transform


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


def pool_roi_points(points: torch.Tensor, feat: torch.Tensor, seg: torch.Tensor, rois: torch.Tensor,
                    cfg: dict, generator: torch.Generator | None = None):
    """RoI point pooling of one frame: ``points [N, 3+]`` (reflectance in column 3 when present),
    ``feat [N, C]``, ``seg [N]`` (stage-1 score), ``rois [R, 7]`` -> ``(pooled [R, S, 6 + C] in
    canonical coordinates, empty [R])``; ``S = cfg["num_points"]``, RoIs enlarged by
    ``cfg["pool_margin"]``, depth normalised by ``cfg["depth_norm"]``."""
    mask = points_in_boxes(points[:, :3], enlarge_boxes(rois.detach(), cfg["pool_margin"]))
    idx, empty = sample_roi_points(mask, cfg["num_points"], generator)
    refl = points[:, 3:4] if points.shape[1] > 3 else points.new_zeros(len(points), 1)
    depth = points[:, :3].norm(dim=1, keepdim=True) / cfg["depth_norm"] - 0.5
    extra = torch.cat([refl, seg.unsqueeze(1), depth, feat], 1)[idx]              # [R, S, 3 + C]
    local = canonical_transform(points[idx][..., :3], rois.detach())               # [R, S, 3]
    pooled = torch.cat([local, extra], -1)
    return pooled.masked_fill(empty[:, None, None], 0.0), empty


class RefineNet(nn.Module):
    """Stage-2 PointNet on the pooled points of each RoI.

    The 6 local channels (canonical xyz, reflectance, stage-1 score, depth) go through an MLP to
    ``local_dim``, are concatenated with the point features and merged to ``merge_dim``; a shared MLP
    (``mlps``) and a max-pool over the points give the RoI feature; two heads output the confidence
    logit and the residual box code. ``norm``: ``bn`` (batch norm in every hidden layer) or
    ``none`` (no normalisation: in training mode too, each RoI's output depends on its points only).

    Shapes: ``[R, S, 6 + feat_dim]`` -> ``(cls [R], reg [R, code_size])``.
    """

    def __init__(self, feat_dim: int, local_dim: int, merge_dim: int, mlps, head_dims, code_size: int = 7,
                 norm: str = "bn"):
        super().__init__()
        self.local = shared_mlp([6, local_dim, local_dim], norm)
        self.merge = linear_act(local_dim + feat_dim, merge_dim, norm)
        self.point = shared_mlp([merge_dim, *mlps], norm)
        self.cls = mlp_head(mlps[-1], head_dims, 1, norm)
        self.reg = mlp_head(mlps[-1], head_dims, code_size, norm)
        self.feat_dim = feat_dim

    def forward(self, x: torch.Tensor):
        x = self.merge(torch.cat([self.local(x[..., :6]), x[..., 6:]], -1))
        g = self.point(x).max(1).values
        return self.cls(g).squeeze(-1), self.reg(g)
