"""PointNet++ multi-scale-grouping backbone of the detector: set abstraction down, feature
propagation back up to every input point."""

from __future__ import annotations

import torch
from torch import nn

from ...ops import (ball_query, farthest_point_sample, gather, group_points, knn, spread_ball_query,
                    three_nn_interpolate)
from .blocks import shared_mlp

#: PointRCNN's backbone (16,384 input points).
KITTI_BACKBONE = dict(
    npoints=(4096, 1024, 256, 64),
    radii=((0.1, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0)),
    nsamples=((16, 32), (16, 32), (16, 32), (16, 32)),
    mlps=(((16, 16, 32), (32, 32, 64)), ((64, 64, 128), (64, 96, 128)),
          ((128, 196, 256), (128, 196, 256)), ((256, 256, 512), (256, 384, 512))),
    fp_mlps=((128, 128), (256, 256), (512, 512), (512, 512)))


class SetAbstraction(nn.Module):
    """One multi-scale set-abstraction level: FPS to ``npoint`` centres, per scale a radius-limited
    kNN group of ``nsample`` points (offsets divided by the radius, concatenated with the
    neighbours' features), shared MLP, max-pool; the scales' outputs concatenated.

    ``pool`` 0 (default): each group holds the ``nsample`` nearest points within the radius
    (:func:`~pointenet.ops.grouping.ball_query`); ``pool`` P > 0: ``nsample`` points spread over
    those of the ``max(P, nsample)`` nearest within the radius
    (:func:`~pointenet.ops.grouping.spread_ball_query`), so that a dense object's group reaches
    across it.

    Shapes: ``xyz [B, N, 3]``, ``feat [B, N, C] | None`` -> ``(xyz [B, npoint, 3], [B, npoint, out_dim])``.
    """

    def __init__(self, in_dim: int, npoint: int, radii, nsamples, mlps, pool: int = 0):
        super().__init__()
        if pool < 0:
            raise ValueError(f"pool must be 0 (nearest neighbours) or positive, got {pool}")
        self.pool = int(pool)
        if not len(radii) == len(nsamples) == len(mlps):
            raise ValueError("a set-abstraction level needs as many radii, nsamples and mlps (one per scale)")
        self.npoint, self.radii, self.nsamples = int(npoint), [float(r) for r in radii], [int(k) for k in nsamples]
        self.mlps = nn.ModuleList(shared_mlp([in_dim + 3, *m]) for m in mlps)
        self.out_dim = sum(m[-1] for m in mlps)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor | None):
        if xyz.shape[1] < max(self.npoint, max(self.nsamples)):
            raise ValueError(f"too few points for this backbone: a level samples {self.npoint} centres with "
                             f"{max(self.nsamples)} neighbours from {xyz.shape[1]} points")
        centres = gather(xyz, farthest_point_sample(xyz, self.npoint))
        return centres, self.group(xyz, feat, centres)

    def group(self, xyz: torch.Tensor, feat: torch.Tensor | None, centres: torch.Tensor) -> torch.Tensor:
        """The level's features at given ``centres [B, S, 3]`` (any points, not only FPS's):
        ``xyz [B, N, 3]``, ``feat [B, N, C] | None`` -> ``[B, S, out_dim]``."""
        d2, idx = knn(centres, xyz, max(min(self.pool, xyz.shape[1]), *self.nsamples))   # pool 0: as before
        select = spread_ball_query if self.pool else ball_query
        outs = []
        for r, k, mlp in zip(self.radii, self.nsamples, self.mlps):
            x = group_points(xyz, feat, centres, select(d2, idx, r, k), r)
            outs.append(mlp(x).max(2).values)
        return torch.cat(outs, -1)


class Propagation(nn.Module):
    """PointNet++ feature propagation: 3-NN inverse-distance interpolation from the coarser level,
    concatenation with the finer level's features, shared MLP.
    Shapes: ``(xyz [B, N, 3], skip [B, N, C_s] | None, src_xyz [B, S, 3], src [B, S, C])`` ->
    ``[B, N, dims[-1]]``."""

    def __init__(self, in_dim: int, dims):
        super().__init__()
        self.mlp = shared_mlp([in_dim, *dims])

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
