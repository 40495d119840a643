"""Multivariate Geometric Encoding (MGE, §3.4): stages of FPS -> kNN -> MLGA -> pooling."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..ops import farthest_point_sample, gather, knn, normal_curvature, pose
from .layers import LinearBN, ResidualBlock, batch_norm_rows, folded
from .maa import MAA, ConcatAggregation

BRANCHES = ("spatial", "normal", "curvature")
OFFSET_NORMS = ("std", "maxabs")


def max_mean_pool(x: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Aggregation used throughout PointeNet and Point-NN: ``max + mean`` over ``dim``.

    Shapes: ``[..., K, C] -> [..., C]`` for the default ``dim=-2``. (With gradients, ``max`` with
    indices is used: its backward scatters to the arg-max instead of building an equality mask.)
    """
    peak = x.max(dim).values if x.requires_grad else x.amax(dim)
    return peak + x.mean(dim)


def normalise_offsets(rel: torch.Tensor, mode: str = "std", eps: float = 1e-5) -> torch.Tensor:
    """Normalise neighbour offsets ``p_j - p_c`` (the ``Delta p_{c,j}`` of eq. 4).

    ``std``: divide by the standard deviation of all offsets of each cloud (the paper's "mean and
    standard deviation"; per cloud so that a shape's output does not depend on its batch-mates).
    ``maxabs``: divide each axis by its largest magnitude in the neighbourhood (released
    ScanObjectNN code).

    Shapes: ``[B, G, K, 3] -> [B, G, K, 3]``.
    """
    if mode == "std":
        std = rel.flatten(1).std(dim=1).view(-1, 1, 1, 1)
        return rel / (std + eps)
    if mode == "maxabs":
        return rel / (rel.abs().amax(-2, keepdim=True) + eps)
    raise ValueError(f"unknown offset normalisation {mode!r}; choose one of {OFFSET_NORMS}")


class SpatialEncoding(nn.Module):
    """Spatial-neighbour encoding, eq. 4: ``f^s = (L([f_j, f_c]) + PosE(dp)) * PosE(dp)``.

    ``L`` is linear + BN + ReLU on the concatenation of neighbour and centre features. The linear
    is applied as two halves before gathering, ``W [f_j, f_c] = W_n f_j + W_c f_c``: the same
    result as concatenating ``K`` copies, with ``1/K`` of the multiply-adds and no copies. With
    ``use_pose=False`` (spatial branch switched off) the PosE weighting is skipped.

    Shapes: feat ``[B, N, C]``, ctr_idx ``[B, G]``, nbr_idx ``[B, G, K]``, offsets
    ``[B, G, K, 3]`` -> ``[B, G, K, D]``.
    """

    def __init__(self, in_dim: int, out_dim: int, alpha: float, beta: float, use_pose: bool = True):
        super().__init__()
        self.linear = LinearBN(2 * in_dim, out_dim)
        self.in_dim, self.out_dim, self.alpha, self.beta, self.use_pose = in_dim, out_dim, alpha, beta, use_pose

    def project(self, feat: torch.Tensor, ctr_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two halves of the linear: ``W_n f`` for every point ``[B, N, D]`` and ``W_c f_c (+ the
        folded batch-norm shift in eval mode)`` for every centre ``[B, G, D]``."""
        lin, bn = self.linear.linear, self.linear.bn
        weight, shift = (lin.weight, None) if bn.training else folded(lin, bn)
        w_nbr, w_ctr = weight.split(self.in_dim, dim=1)
        ctr = gather(feat, ctr_idx) @ w_ctr.T
        return feat @ w_nbr.T, ctr if shift is None else ctr + shift

    def encode(self, proj: torch.Tensor, ctr: torch.Tensor, nbr_idx: torch.Tensor,
               offsets: torch.Tensor) -> torch.Tensor:
        """Eq. 4 for the neighbourhoods ``nbr_idx [B, g, K]`` of centres ``ctr [B, g, D]``, from the
        projections of :meth:`project`. Returns ``[B, g, K, D]``."""
        bn = self.linear.bn
        f = gather(proj, nbr_idx)
        if bn.training:
            f = f + ctr.unsqueeze(-2)
            f = batch_norm_rows(f.reshape(-1, self.out_dim), bn, relu=True).reshape(f.shape)
        else:
            f = f.add_(ctr.unsqueeze(-2)).relu_()
        if not self.use_pose:
            return f
        w = pose(offsets, self.out_dim, self.alpha, self.beta)
        return (f + w) * w if torch.is_grad_enabled() else f.add_(w).mul_(w)

    def forward(self, feat: torch.Tensor, ctr_idx: torch.Tensor, nbr_idx: torch.Tensor,
                offsets: torch.Tensor) -> torch.Tensor:
        return self.encode(*self.project(feat, ctr_idx), nbr_idx, offsets)


class SurfaceEmbedding(nn.Module):
    """Embeds a pseudo-normal or pseudo-curvature vector ``[..., 3] -> [..., dim]``.

    ``linear``: linear + BN + ReLU (the released code); ``pose``: parameter-free PosE (the paper's
    ``f^n = PosE(N_c)``, ``f^c = PosE(C_c)``).
    """

    def __init__(self, dim: int, mode: str, alpha: float, beta: float):
        super().__init__()
        if mode not in ("linear", "pose"):
            raise ValueError(f"unknown surface embedding {mode!r}; choose 'linear' or 'pose'")
        self.embed = LinearBN(3, dim) if mode == "linear" else None
        self.dim, self.alpha, self.beta = dim, alpha, beta

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        if self.embed is not None:
            return self.embed(v)
        return pose(v, self.dim, self.alpha, self.beta)


@dataclass
class StageConfig:
    """Settings of one MLGA stage (see :class:`MLGA`)."""

    in_dim: int
    out_dim: int
    blocks: int = 1
    surface_neighbours: int | None = None
    branches: tuple[str, ...] = BRANCHES
    aggregation: str = "maa"
    maa_tail: str = "none"
    surface_embedding: str = "linear"
    offset_norm: str = "std"
    alpha: float = 1000.0
    beta: float = 100.0
    keep_unused: bool = False


class MLGA(nn.Module):
    """Multivariate Local Geometry Aggregation (Fig. 3) for one stage.

    1. spatial branch: eq. 4 on each neighbourhood, ``blocks`` residual MLPs, max + mean pooling;
    2. normal / curvature branches: eqs. 5-6 on the ``surface_neighbours`` nearest neighbours of
       each centre, embedded to ``out_dim`` channels (skipped when ``surface_neighbours`` is None);
    3. MAA (eq. 7) or concatenation over the active branches.

    ``keep_unused=True`` allocates the surface embeddings and MAA even in a stage without surface
    neighbours, as the released code does; they stay unused (no gradient) and exist only so that
    parameter counts and state-dict layout match the release.
    """

    def __init__(self, cfg: StageConfig):
        super().__init__()
        unknown = set(cfg.branches) - set(BRANCHES)
        if unknown:
            raise ValueError(f"unknown geometry branch(es) {sorted(unknown)}; choose from {BRANCHES}")
        self.cfg = cfg
        d = cfg.out_dim
        self.spatial = SpatialEncoding(cfg.in_dim, d, cfg.alpha, cfg.beta, "spatial" in cfg.branches)
        self.blocks = nn.Sequential(*[ResidualBlock(d, d // 2) for _ in range(cfg.blocks)])
        self.surface = [b for b in ("normal", "curvature") if b in cfg.branches]
        if cfg.surface_neighbours is None:
            self.surface = []
        alloc = self.surface or (["normal", "curvature"] if cfg.keep_unused else [])
        self.embed = nn.ModuleDict({b: SurfaceEmbedding(d, cfg.surface_embedding, cfg.alpha, cfg.beta)
                                    for b in alloc})
        self.aggregate = None
        if alloc:
            agg = {"maa": MAA, "concat": ConcatAggregation}.get(cfg.aggregation)
            if agg is None:
                raise ValueError(f"unknown aggregation {cfg.aggregation!r}; choose 'maa' or 'concat'")
            self.aggregate = agg(d, 1 + len(alloc), cfg.maa_tail)

    #: In eval mode (no gradients), neighbourhoods are processed in chunks of about this many
    #: bytes per intermediate tensor, so that the elementwise passes run in cache (exact: every
    #: neighbourhood is independent once the batch norms are folded).
    chunk_bytes = 1 << 21

    def _chunks(self, shape: torch.Size) -> list[slice]:
        B, G, K = shape
        if self.training or torch.is_grad_enabled():
            return [slice(0, G)]
        step = max(1, self.chunk_bytes // (4 * B * K * self.cfg.out_dim))
        return [slice(i, i + step) for i in range(0, G, step)]

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, ctr_idx: torch.Tensor,
                nbr_idx: torch.Tensor) -> torch.Tensor:
        """Args: xyz ``[B, N, 3]``, feat ``[B, N, C]``, ctr_idx ``[B, G]``, nbr_idx ``[B, G, K]``
        (nearest first). Returns ``[B, G, out_dim]``."""
        ctr_xyz, nbr_xyz = gather(xyz, ctr_idx), gather(xyz, nbr_idx)
        offsets = normalise_offsets(nbr_xyz - ctr_xyz.unsqueeze(-2), self.cfg.offset_norm)
        proj, ctr = self.spatial.project(feat, ctr_idx)
        f = torch.cat([max_mean_pool(self.blocks(self.spatial.encode(proj, ctr[:, s], nbr_idx[:, s], offsets[:, s])))
                       for s in self._chunks(nbr_idx.shape)], 1)
        if not self.surface:
            return f
        normal, curvature = normal_curvature(nbr_xyz[:, :, : self.cfg.surface_neighbours])
        geo = {"normal": normal, "curvature": curvature}
        return self.aggregate([f] + [self.embed[b](geo[b]) for b in self.surface])


class MGE(nn.Module):
    """Multivariate Geometric Encoding: raw-point embedding, then MLGA stages.

    Stage ``i`` picks ``N_{i-1} // reducers[i]`` centres by FPS (start index 0), groups their
    ``k`` nearest neighbours and runs :class:`MLGA`.

    Shapes: xyz ``[B, N, 3]``, features ``[B, N, in_channels]`` -> a list of ``num_stages + 1``
    levels ``(xyz_i [B, N_i, 3], feat_i [B, N_i, dims[i]])``, level 0 being the embedded input.
    """

    def __init__(self, in_channels: int, embed_dim: int, k: int, reducers: list[int],
                 dim_expansion: list[int], blocks: list[int],
                 surface_neighbours: list[int | None], **stage_kwargs):
        super().__init__()
        n = len(reducers)
        for name, v in (("dim_expansion", dim_expansion), ("blocks", blocks),
                        ("surface_neighbours", surface_neighbours)):
            if len(v) != n:
                raise ValueError(f"{name} has {len(v)} entries but there are {n} stages (reducers)")
        for s in surface_neighbours:
            if s is not None and not 1 <= s <= k:
                raise ValueError(f"surface_neighbours entries must be in [1, k={k}] or null, got {s}")
        self.k, self.reducers = k, list(reducers)
        self.embed = LinearBN(in_channels, embed_dim)
        self.dims = [embed_dim]
        self.stages = nn.ModuleList()
        for i in range(n):
            d = self.dims[-1]
            cfg = StageConfig(in_dim=d, out_dim=d * dim_expansion[i], blocks=blocks[i],
                              surface_neighbours=surface_neighbours[i], **stage_kwargs)
            self.stages.append(MLGA(cfg))
            self.dims.append(cfg.out_dim)

    def min_points(self) -> int:
        """Fewest input points for which every stage has at least ``k`` points to group from."""
        n = self.k
        for r in reversed(self.reducers[:-1]):
            n *= r
        return max(n, self.k)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        f = self.embed(features)
        levels = [(xyz, f)]
        for r, stage in zip(self.reducers, self.stages):
            N = xyz.shape[1]
            if N // r < 1 or N < self.k:
                raise ValueError(f"too few points: a stage needs at least k={self.k} points and "
                                 f"{r} per group, got {N} (the input needs >= {self.min_points()})")
            ctr_idx = farthest_point_sample(xyz, N // r)
            _, nbr_idx = knn(gather(xyz, ctr_idx), xyz, self.k)
            f = stage(xyz, f, ctr_idx, nbr_idx)
            xyz = gather(xyz, ctr_idx)
            levels.append((xyz, f))
        return levels
