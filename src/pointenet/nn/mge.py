"""Multivariate Geometric Encoding (MGE, §3.4): stages of FPS -> kNN -> MLGA -> pooling."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Iterator

import torch
from torch import nn

from ..ops import (farthest_point_sample, gather, knn, normal_curvature, pose, pose_difference, pose_factors,
                   pose_table)
from ..ops._checks import tracing
from .fused import (EVAL_BLOCK_BYTES, batch_norm_rows, block_rows, encode_train, flat_rows, fused_training,
                    in_place_eval, residual_pool_train, residual_relu_pool)
from .layers import LinearBN, ResidualBlock, folded, residual_chain_
from .maa import MAA, ConcatAggregation

BRANCHES = ("spatial", "normal", "curvature")
OFFSET_NORMS = ("std", "maxabs")


def __getattr__(name: str):
    """Aliases until the next release: the kernel names of :mod:`pointenet.nn.fused` (e.g.
    ``product``, ``column_sum``) resolve here too, with a ``DeprecationWarning``."""
    from . import fused

    if name in fused.__all__:
        warnings.warn(f"pointenet.nn.mge.{name} is pointenet.nn.fused.{name}", DeprecationWarning, stacklevel=2)
        return getattr(fused, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def max_mean_pool(x: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Aggregation used throughout PointeNet and Point-NN: ``max + mean`` over ``dim``.

    Shapes: ``[..., K, C] -> [..., C]`` for the default ``dim=-2``. (With gradients, ``max`` with
    indices is used: its backward scatters to the arg-max instead of building an equality mask.)
    """
    peak = x.max(dim).values if x.requires_grad else x.amax(dim)
    return peak + x.mean(dim)


def residual_max_mean_pool(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``max_mean_pool(relu(y + x))`` over the neighbour axis: the end of a residual block and
    the pooling of an MLGA stage in one step. Shapes: ``[..., K, D]`` twice -> ``[..., D]``."""
    if torch.is_grad_enabled() and (y.requires_grad or x.requires_grad):
        return residual_relu_pool(y, x)
    return max_mean_pool(y.add_(x).relu_() if not torch.is_grad_enabled() else (y + x).relu())


def normalise_offsets(rel: torch.Tensor, mode: str = "std", eps: float = 1e-5) -> torch.Tensor:
    """Normalise neighbour offsets ``p_j - p_c`` (the ``Delta p_{c,j}`` of eq. 4).

    ``std``: divide by the standard deviation of all offsets of each cloud (the paper's "mean and
    standard deviation"; per cloud so that a shape's output does not depend on its batch-mates).
    ``maxabs``: divide each axis by its largest magnitude in the neighbourhood (released
    ScanObjectNN code).

    Shapes: ``[B, G, K, 3] -> [B, G, K, 3]``.
    """
    if mode == "std":
        return rel / offset_scale(rel, eps).view(-1, 1, 1, 1)
    if mode == "maxabs":
        return rel / (rel.abs().amax(-2, keepdim=True) + eps)
    raise ValueError(f"unknown offset normalisation {mode!r}; choose one of {OFFSET_NORMS}")


def offset_scale(rel: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """The ``std`` normaliser of :func:`normalise_offsets`: standard deviation of all offsets of
    each cloud, plus ``eps``. Shapes: ``[B, G, K, 3] -> [B]``."""
    return rel.flatten(1).std(dim=1) + eps


class SpatialEncoding(nn.Module):
    """Spatial-neighbour encoding, eq. 4: ``f^s = (L([f_j, f_c]) + PosE(dp)) * PosE(dp)``.

    ``L`` is linear + BN + ReLU on the concatenation of neighbour and centre features. The linear
    is applied as two halves before gathering, ``W [f_j, f_c] = W_n f_j + W_c f_c``: the same
    result as concatenating ``K`` copies, with ``1/K`` of the multiply-adds and no copies. With
    ``use_pose=False`` (spatial branch switched off) the PosE weighting is skipped.

    Shapes: feat ``[B, N, C]``, ctr_idx ``[B, G]``, nbr_idx ``[B, G, K]``, PosE weights
    ``PosE(dp)`` ``[B, G, K, D]`` (None without the PosE weighting) -> ``[B, G, K, D]``.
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

    def pose_source(self, xyz: torch.Tensor, ctr_idx: torch.Tensor, nbr_idx: torch.Tensor,
                    offset_norm: str = "std") -> tuple[str, torch.Tensor | None, tuple | None]:
        """What the PosE weights of the normalised offsets are computed from.

        ``("table", t [B, N, 2D], (a, b))``, ``a, b [B, G, 1, D]``: with the ``std`` normalisation (one scale
        per cloud) and no gradient wanted for ``xyz``, :func:`~pointenet.ops.pose.pose_table` of
        every point once (float64 trigonometry) and each offset's encoding by angle addition
        (:func:`~pointenet.ops.pose.pose_difference`): more accurate than float32 sines of the
        offsets, and two multiply-adds per channel instead of a sine or cosine (``a, b``: the
        centres' :func:`~pointenet.ops.pose.pose_factors`).
        ``("offsets", offsets [B, G, K, 3], None)``: the normalised offsets, encoded directly.
        ``("none", None, None)``: no PosE weighting (spatial branch off).
        """
        if not self.use_pose:
            return "none", None, None
        rel = gather(xyz, nbr_idx) - gather(xyz, ctr_idx).unsqueeze(-2)
        if offset_norm != "std" or (xyz.requires_grad and torch.is_grad_enabled()):
            return "offsets", normalise_offsets(rel, offset_norm), None
        scale = offset_scale(rel).to(torch.float64).view(-1, 1, 1)
        table = pose_table(xyz.detach().to(torch.float64) / scale, self.out_dim, self.alpha, self.beta,
                           dtype=xyz.dtype)
        return "table", table, pose_factors(gather(table, ctr_idx).unsqueeze(-2))

    def encode(self, xyz: torch.Tensor, feat: torch.Tensor, ctr_idx: torch.Tensor, nbr_idx: torch.Tensor,
               offset_norm: str = "std", centres_per_block: int | None = None,
               shift: torch.Tensor | None = None) -> Iterator[torch.Tensor]:
        """Eq. 4 for every neighbourhood, in blocks of ``centres_per_block`` consecutive centres of the
        flattened ``[B * G]`` centres (all at once by default): xyz ``[B, N, 3]``, feat
        ``[B, N, C]`` -> ``[m, K, D]`` blocks of the ``[B * G, K, D]`` encodings, in order.

        A block's centres belong to one or two clouds, so its gathers read a cloud's rows, which
        stay in cache. Without gradients every step after the gathers works in place, and
        ``shift [D]`` (eval only) is added in the same pass as the PosE weighting.
        """
        D, bn = self.out_dim, self.linear.bn
        B, N = xyz.shape[:2]
        proj, ctr = self.project(feat, ctr_idx)
        kind, src, factors = self.pose_source(xyz, ctr_idx, nbr_idx, offset_norm)
        rows, K = flat_rows(nbr_idx, N), nbr_idx.shape[-1]
        proj, ctr = proj.reshape(B * N, D), ctr.reshape(-1, D)
        if kind == "table":
            src, factors = src.reshape(B * N, -1), tuple(f.reshape(-1, 1, D) for f in factors)
        elif kind == "offsets":
            src = src.flatten(0, 1)
        if fused_training(bn, rows.numel()) and not (kind == "offsets" and src.requires_grad):
            yield encode_train(proj, ctr, rows, self._weights(kind, src, factors, rows), bn)
            return
        fused = in_place_eval(bn.training)
        step = centres_per_block or rows.shape[0]
        for s in range(0, rows.shape[0], step):
            blk = slice(s, s + step)
            f = gather(proj.unsqueeze(0), rows[blk].reshape(1, -1)).view(-1, K, D)
            if bn.training:
                f = batch_norm_rows((f + ctr[blk, None]).reshape(-1, D), bn, relu=True).view(-1, K, D)
            else:
                f = f.add_(ctr[blk, None]).relu_() if fused else (f + ctr[blk, None]).relu()
            w = self._block_weights(kind, src, factors, rows, blk, fused)
            if w is None:
                f = f if shift is None else f.add_(shift)
            elif fused:
                f = f.add_(w).mul_(w) if shift is None else torch.addcmul(shift, f.add_(w), w, out=f)
            else:
                f = (f + w) * w if shift is None else torch.addcmul(shift, f + w, w)
            yield f

    def _block_weights(self, kind: str, src: torch.Tensor | None, factors: tuple | None, rows: torch.Tensor,
                       blk: slice, in_place: bool = False, out: torch.Tensor | None = None) -> torch.Tensor | None:
        """PosE weights ``[m, K, D]`` of the centres ``blk`` of the flattened ``[B * G]`` centres,
        from :meth:`pose_source`'s (flattened) outputs; ``in_place`` reuses the gathered table rows
        as the result's buffer, ``out`` writes into a given one."""
        if kind == "none":
            return None
        if kind == "offsets":
            return pose(src[blk], self.out_dim, self.alpha, self.beta)
        idx, shape = rows[blk].reshape(-1), (*rows[blk].shape, -1)
        # traced: the table's halves gathered apart (an exported graph copies slices of gathered rows)
        if tracing():
            t = tuple(h.index_select(0, idx).view(shape) for h in src.chunk(2, -1))
        else:
            t = src.index_select(0, idx).view(shape)
            out = t[..., :self.out_dim] if in_place else out
        return pose_difference(t, (factors[0][blk], factors[1][blk]), out=out)

    def _weights(self, kind: str, src: torch.Tensor | None, factors: tuple | None,
                 rows: torch.Tensor) -> torch.Tensor | None:
        """All PosE weights ``[B * G, K, D]`` (no gradient), in blocks of the flattened centres."""
        if kind in ("none", "offsets"):
            return self._block_weights(kind, src, factors, rows, slice(None))
        w = src.new_empty(*rows.shape, self.out_dim)
        step = block_rows(src.element_size() * src.shape[-1] * rows.shape[1])
        with torch.no_grad():
            for s in range(0, rows.shape[0], step):
                self._block_weights(kind, src, factors, rows, slice(s, s + step), out=w[s:s + step])
        return w

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, ctr_idx: torch.Tensor,
                nbr_idx: torch.Tensor, offset_norm: str = "std") -> torch.Tensor:
        """Eq. 4 for every neighbourhood: xyz ``[B, N, 3]``, feat ``[B, N, C]`` -> ``[B, G, K, D]``."""
        return next(self.encode(xyz, feat, ctr_idx, nbr_idx, offset_norm)).view(*nbr_idx.shape, -1)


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
    #: neighbourhood is independent once the batch norms are folded). Export sets it huge (one
    #: chunk, a smaller graph).
    chunk_bytes = EVAL_BLOCK_BYTES

    def _centres_per_block(self, K: int) -> int | None:
        """Centres per block in eval mode (None: all at once)."""
        if self.training or torch.is_grad_enabled():
            return None
        return block_rows(4 * K * self.cfg.out_dim, self.chunk_bytes)

    def _residual_pool(self, f: torch.Tensor) -> torch.Tensor:
        """The residual blocks and the max + mean pooling, any mode: ``[..., K, D] -> [..., D]``."""
        if not len(self.blocks):
            return max_mean_pool(f)
        for block in self.blocks[:-1]:
            f = block(f)
        last = self.blocks[-1]
        if fused_training(last.inner.bn, f.numel() // f.shape[-1]) and last.outer.bn.training:
            K, D = f.shape[-2:]
            return residual_pool_train(last, f.reshape(-1, K, D)).reshape(*f.shape[:-2], D)
        return residual_max_mean_pool(last.branch(f), f)

    def _residual_pool_in_place(self, f: torch.Tensor) -> torch.Tensor:
        """:meth:`_residual_pool` in eval mode without gradients, overwriting ``f [m, K, D]``, which
        holds the encodings plus the first block's outer bias (:meth:`ResidualBlock.accumulate_`)."""
        residual_chain_(self.blocks, f.view(-1, f.shape[-1]), shifted=True)
        return max_mean_pool(f)

    def _in_place(self) -> bool:
        """Whether the residual blocks run in place on the encodings (eval, no gradients, no export)."""
        return len(self.blocks) > 0 and in_place_eval(self.training)

    def forward(self, xyz: torch.Tensor, feat: torch.Tensor, ctr_idx: torch.Tensor,
                nbr_idx: torch.Tensor) -> torch.Tensor:
        """Args: xyz ``[B, N, 3]``, feat ``[B, N, C]``, ctr_idx ``[B, G]``, nbr_idx ``[B, G, K]``
        (nearest first). Returns ``[B, G, out_dim]``."""
        in_place = self._in_place()
        encodings = self.spatial.encode(xyz, feat, ctr_idx, nbr_idx, self.cfg.offset_norm,
                                        self._centres_per_block(nbr_idx.shape[-1]),
                                        self.blocks[0].outer_bias() if in_place else None)
        pool = self._residual_pool_in_place if in_place else self._residual_pool
        f = torch.cat([pool(e) for e in encodings], 0).view(*ctr_idx.shape, -1)
        if not self.surface:
            return f
        normal, curvature = normal_curvature(gather(xyz, nbr_idx[:, :, : self.cfg.surface_neighbours]))
        geo = {"normal": normal, "curvature": curvature}
        return self.aggregate([f] + [self.embed[b](geo[b]) for b in self.surface])


def _fps_prefix(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """FPS of ``n`` points from a cloud that is itself an FPS sample in pick order: its first
    ``n`` points ``[B, n]``. (Pick ``i + 1`` of the larger FPS is the point farthest from picks
    ``1..i`` among all points, hence also among the sampled ones, ties included, and the start
    index 0 is pick 1; so sampling again repeats the same picks. Tested against FPS.)"""
    return torch.arange(n, device=xyz.device).expand(xyz.shape[0], n)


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
        for i, (r, stage) in enumerate(zip(self.reducers, self.stages)):
            N = xyz.shape[1]
            if N // r < 1 or N < self.k:
                raise ValueError(f"too few points: a stage needs at least k={self.k} points and "
                                 f"{r} per group, got {N} (the input needs >= {self.min_points()})")
            ctr_idx = farthest_point_sample(xyz, N // r) if i == 0 else _fps_prefix(xyz, N // r)
            _, nbr_idx = knn(gather(xyz, ctr_idx), xyz, self.k)
            f = stage(xyz, f, ctr_idx, nbr_idx)
            xyz = gather(xyz, ctr_idx)
            levels.append((xyz, f))
        return levels
