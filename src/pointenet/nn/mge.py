"""Multivariate Geometric Encoding (MGE, §3.4): stages of FPS -> kNN -> MLGA -> pooling."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import torch
from torch import nn

from ..ops import (farthest_point_sample, gather, knn, normal_curvature, pose, pose_difference, pose_factors,
                   pose_table)
from ..ops._checks import tracing
from .layers import (LinearBN, ResidualBlock, _backward_coefficients, _batch_stats, _block_stats, _grad_stats,
                     batch_norm_rows, block_rows, bn_train_backward, bn_train_forward, column_sum, folded,
                     fused_training, in_place_eval, product, relu_grad, residual_chain_, synced, update_running_stats,
                     weight_grad)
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


def _pool_block(z: torch.Tensor, out: torch.Tensor, peak: torch.Tensor) -> None:
    """Max + mean over ``K`` of one block ``z [m, K, D]`` (after the ReLU) into ``out [m, D]``,
    keeping the maxima in ``peak [m, D]`` for :func:`_pool_block_grad` (no indices: ``max`` with
    indices costs 5-10x ``amax``)."""
    torch.add(torch.amax(z, 1, out=peak), z.mean(1), out=out)


def _pool_block_grad(grad: torch.Tensor, z: torch.Tensor, peak: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Gradient of :func:`_pool_block` of ``relu(z)`` with respect to ``z [m, K, D]`` (before the
    ReLU), from the pooled gradient ``grad [m, D]``, written into ``out``: ``1/K`` everywhere plus
    the pooled gradient at the maxima (found again by equality; exact ties share it equally, as
    ``torch.amax``'s own backward does), masked by the ReLU."""
    g = grad.unsqueeze(1)
    top = torch.eq(z, peak.unsqueeze(1), out=out)
    torch.addcmul(g / z.shape[1], top, g / top.sum(1, keepdim=True).clamp_min_(1), out=top)
    return relu_grad(top, z, out=out)


class _ResidualReluPool(torch.autograd.Function):
    """``max_mean_pool(relu(y + x))`` over ``K`` for ``y, x [R, K, D]`` (training path).

    The sum, ReLU and pooling run block by block in cache and ``relu(y + x)`` is never stored;
    the backward rebuilds each block's gradient (:func:`_pool_block_grad`) in cache and writes it
    once. The same gradient goes to ``y`` and ``x``.
    """

    @staticmethod
    def forward(ctx, y, x):
        R, K, D = y.shape
        step = block_rows(y.element_size() * K * D)
        out, peak = y.new_empty(R, D), y.new_empty(R, D)
        for s in range(0, R, step):
            blk = slice(s, s + step)
            _pool_block((y[blk] + x[blk]).relu_(), out[blk], peak[blk])
        ctx.save_for_backward(y, x, peak)
        ctx.step = step
        return out

    @staticmethod
    def backward(ctx, grad):
        y, x, peak = ctx.saved_tensors
        dy = torch.empty_like(y)
        for s in range(0, y.shape[0], ctx.step):
            blk = slice(s, s + ctx.step)
            _pool_block_grad(grad[blk], y[blk] + x[blk], peak[blk], dy[blk])
        return dy, dy


class _ResidualPoolTrain(torch.autograd.Function):
    """Training path of a stage's last residual block and its pooling in one function:
    ``max_mean_pool(relu(BN2(W2 relu(BN1(W1 x + b1)) + b2) + x))`` over ``K``, batch statistics.

    The outer batch norm's output and the residual sum are never stored: they are recomputed
    block by block in cache, in forward (pooling) and backward (where the ReLU mask, the pooled
    gradient and the batch-norm coefficients meet; :func:`_pool_block`, :func:`_pool_block_grad`).
    The input gradient is the residual's
    gradient with the inner product's ``dh1 W1`` accumulated into it in place (no sum of two
    gradient tensors).

    Shapes: x ``[R, K, D]``, w1 ``[H, D]``, w2 ``[D, H]`` -> ``[R, D]``.
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, x, w1, b1, g1, beta1, w2, b2, g2, beta2, eps, sync):
        R, K, D = x.shape
        # the biases before batch norm with batch statistics cancel in its output: the products
        # run without them (``addmm`` with a bias first copies it into the output, a pass of its
        # own, 2x the product's time on these narrow shapes) and only the means record them
        h1 = product(x.view(-1, D), w1)
        y1, mean1, var1, inv1, M = bn_train_forward(h1, g1, beta1, eps[0], True, sync[0])
        h2 = product(y1, w2).view(R, K, D)
        step = block_rows(h2.element_size() * K * D)
        blocks = [slice(s, s + step) for s in range(0, R, step)]
        total, sumsq, M2 = _block_stats(h2[b].view(-1, D) for b in blocks)
        mean2, var2, inv2, M2 = _batch_stats(total, sumsq, M2, eps[1], sync[1])
        scale2 = g2 * inv2
        shift2 = beta2 - mean2 * scale2
        out, peak = x.new_empty(R, D), x.new_empty(R, D)
        for b in blocks:
            _pool_block(torch.addcmul(shift2, h2[b], scale2).add_(x[b]).relu_(), out[b], peak[b])
        ctx.save_for_backward(x, w1, h1, y1, mean1, inv1, g1, w2, h2, peak, mean2, inv2, g2, scale2, shift2)
        ctx.blocks, ctx.M, ctx.sync, ctx.bias = blocks, (M, M2), sync, (b1 is not None, b2 is not None)
        mean1, mean2 = (m if b is None else m + b for m, b in ((mean1, b1), (mean2, b2)))
        ctx.mark_non_differentiable(mean1, var1, mean2, var2)
        return out, mean1, var1, M, mean2, var2, M2

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad, *_unused):
        x, w1, h1, y1, mean1, inv1, g1, w2, h2, peak, mean2, inv2, g2, scale2, shift2 = ctx.saved_tensors
        D = x.shape[-1]
        dx, dh2 = torch.empty_like(x), torch.empty_like(h2)
        # d loss / d (BN2 output + x), the residual's gradient, into dx
        gsum, gx = _grad_stats((_pool_block_grad(grad[b], torch.addcmul(shift2, h2[b], scale2).add_(x[b]),
                                                 peak[b], dx[b]).view(-1, D), h2[b].view(-1, D))
                               for b in ctx.blocks)
        dg2, dbeta2, a, bb, c = _backward_coefficients(gsum, gx, mean2, inv2, g2, ctx.M[1], ctx.sync[1])
        for b in ctx.blocks:
            torch.addcmul(c, dx[b], a, out=dh2[b]).addcmul_(h2[b], bb)
        dh2 = dh2.view(-1, D)
        dw2 = weight_grad(dh2, y1)
        dh1 = product(dh2, w2.T)
        dh1, dg1, dbeta1 = bn_train_backward(dh1, h1, y1, mean1, inv1, g1, ctx.M[0], True, ctx.sync[0], out=dh1)
        dw1 = weight_grad(dh1, x.view(-1, D))
        dx.view(-1, D).addmm_(dh1, w1)
        # a bias followed by batch norm with batch statistics has zero gradient (the statistics
        # absorb it): exact zeros rather than sums of rounding noise
        db1, db2 = (torch.zeros_like(m) if has else None for m, has in zip((mean1, mean2), ctx.bias))
        return dx, dw1, db1, dg1, dbeta1, dw2, db2, dg2, dbeta2, None, None


def residual_pool_train(block: ResidualBlock, x: torch.Tensor) -> torch.Tensor:
    """``max_mean_pool(block(x))`` over ``K`` in training mode by :class:`_ResidualPoolTrain`.
    Shapes: ``[R, K, D] -> [R, D]``."""
    (l1, bn1), (l2, bn2) = (block.inner.linear, block.inner.bn), (block.outer.linear, block.outer.bn)
    out, mean1, var1, M1, mean2, var2, M2 = _ResidualPoolTrain.apply(
        x, l1.weight, l1.bias, bn1.weight, bn1.bias, l2.weight, l2.bias, bn2.weight, bn2.bias,
        (bn1.eps, bn2.eps), (synced(bn1), synced(bn2)))
    update_running_stats(bn1, mean1, var1, M1)
    update_running_stats(bn2, mean2, var2, M2)
    return out


def _pair_stats(proj: torch.Tensor, ctr: torch.Tensor, rows: torch.Tensor, rtol: float = 1e-2):
    """Column sums and sums of squared deviations of ``u = proj_j + ctr_c`` over every pair
    (centre ``c``, neighbour ``j``) without forming the pairs: ``(total [D], M2 [D], R K)``, or
    None where the shortcut would lose digits.

    With ``a = proj - mean(proj)``, ``b = ctr - mean(ctr)`` and each centre's neighbour sums
    ``S_c = sum_j a_j``, ``T_c = sum_j a_j^2`` (one ``embedding_bag`` over ``[a, a^2]``, read
    only), ``sum (a_j + b_c)^2 = sum_c (T_c + 2 b_c S_c + K b_c^2)``, combined in float64. That
    sum has cancelled when ``M2`` is small next to ``sum T + K sum b^2`` (``a`` and ``b`` opposed:
    the linear computing nearly ``f_j - f_c``); below ``rtol`` of it the caller takes the exact
    statistics of the formed pairs instead.

    Shapes: proj ``[P, D]``, ctr ``[R, D]``, rows ``[R, K]`` (indices into ``proj``).
    """
    R, K = rows.shape
    n, D = R * K, proj.shape[1]
    shift_a, shift_b = proj.mean(0), ctr.mean(0)
    a, b = proj - shift_a, (ctr - shift_b).double()
    S, T = nn.functional.embedding_bag(rows, torch.cat([a, a * a], 1), mode="sum").double().split(D, 1)
    total = S.sum(0) + K * b.sum(0)
    terms = T.sum(0) + K * b.square().sum(0)
    M2 = terms + 2 * (b * S).sum(0) - total.square() / n
    if bool((M2 < rtol * terms).any()):
        return None
    total = total + n * (shift_a + shift_b).double()
    return total.to(proj.dtype), M2.to(proj.dtype), n


class _SpatialEncodingTrain(torch.autograd.Function):
    """Training path of eq. 4: ``(relu(BN(proj_j + ctr_c)) + w) * w`` for every neighbour ``j`` of
    every centre ``c``, batch statistics over all neighbours.

    The gathered, summed and normalised neighbourhood tensors are never stored: each block of
    centres is gathered from the (small) per-point projections, summed, normalised and weighted
    in cache, in forward and again in backward, which writes each block's gradient once and sums
    it per point at the end (:func:`_point_sums`). Only the output is written in forward (the
    input ``w`` is read). The batch statistics come from per-centre neighbour sums
    (:func:`_pair_stats`), and then the backward needs one sweep (:meth:`_one_sweep`); where
    those sums would cancel, from the formed pairs, and then the backward takes two
    (statistics, then gradients).

    Shapes: proj ``[P, D]`` (all points, flat), ctr ``[R, D]`` (all centres, flat), rows
    ``[R, K]`` (flat point index of each neighbour), w ``[R, K, D]`` or None -> ``[R, K, D]``.
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, proj, ctr, rows, w, weight, bias, eps, sync):
        R, K = rows.shape
        D = proj.shape[1]
        step = block_rows(proj.element_size() * K * D)
        blocks = [slice(s, s + step) for s in range(0, R, step)]

        def summed(blk):  # proj_j + ctr_c for the centres in blk: [m, K, D], in cache
            return proj.index_select(0, rows[blk].reshape(-1)).view(-1, K, D).add_(ctr[blk].unsqueeze(1))
        stats = _pair_stats(proj, ctr, rows)
        total, sumsq, M = stats if stats is not None else _block_stats(summed(b).view(-1, D) for b in blocks)
        mean, var, invstd, M = _batch_stats(total, sumsq, M, eps, sync)
        scale = weight * invstd
        shift = bias - mean * scale
        out = proj.new_empty(R, K, D)
        for b in blocks:
            y = torch.addcmul(shift, summed(b), scale, out=out[b]).relu_()
            if w is not None:
                y.add_(w[b]).mul_(w[b])
        ctx.save_for_backward(proj, ctr, rows, w, mean, invstd, weight, scale, shift)
        ctx.summed, ctx.blocks, ctx.M, ctx.sync, ctx.paired = summed, blocks, M, sync, stats is not None
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var, M

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad, _grad_mean, _grad_var, _grad_m=None):
        proj, ctr, rows, w, mean, invstd, weight, scale, shift = ctx.saved_tensors
        D = proj.shape[1]

        def masked(b, u, out=None):  # d out / d BN-output, in cache
            g = grad[b] if w is None else grad[b] * w[b]
            return relu_grad(g, torch.addcmul(shift, u, scale), out=out)
        if ctx.paired:
            return _SpatialEncodingTrain._one_sweep(ctx, proj, ctr, rows, masked, mean, invstd, weight)
        def pairs():  # (d out / d BN-input, BN input) per block, in cache
            for b in ctx.blocks:
                u = ctx.summed(b)
                yield masked(b, u).view(-1, D), u.view(-1, D)
        gsum, gx = _grad_stats(pairs())
        dweight, dbias, a, bb, c = _backward_coefficients(gsum, gx, mean, invstd, weight, ctx.M, ctx.sync)
        du, dctr = proj.new_empty(*rows.shape, D), torch.empty_like(ctr)
        for b in ctx.blocks:
            u = ctx.summed(b)
            torch.addcmul(c, masked(b, u), a, out=du[b]).addcmul_(u, bb)
            torch.sum(du[b], 1, out=dctr[b])
        order, offsets, _ = _pairs_by_point(rows, proj.shape[0])
        return _point_sums(du.view(-1, D), order, offsets), dctr, None, None, dweight, dbias, None, None

    @staticmethod
    def _one_sweep(ctx, proj, ctr, rows, masked, mean, invstd, weight):
        """The backward in one sweep (where the forward's :func:`_pair_stats` held, so ``proj`` and
        ``ctr`` do not cancel): the input gradient ``du = c + a m + b u`` is affine in the masked
        gradient ``m`` and ``u = proj_j + ctr_c``, so its sums per point (``dproj``) and per centre
        (``dctr``) follow from those of ``m`` and ``u``, and so do ``sum(m)`` and
        ``sum(m u) = sum_c ctr_c M_c + sum_p proj_p M_p``; the sweep makes each block's ``u`` and
        ``m`` once and reduces them, instead of once for the statistics and again for ``du``."""
        K, D = rows.shape[1], proj.shape[1]
        m = proj.new_empty(*rows.shape, D)
        Mc, Uc = torch.empty_like(ctr), torch.empty_like(ctr)  # sums of m and u per centre
        for b in ctx.blocks:
            u = ctx.summed(b)
            torch.sum(masked(b, u, out=m[b]), 1, out=Mc[b])
            torch.sum(u, 1, out=Uc[b])
        # and per point: u's from the point's count and the centres it neighbours (no pass over u)
        order, offsets, count = _pairs_by_point(rows, proj.shape[0])
        count = count.to(proj.dtype).unsqueeze(1)
        Mp = _point_sums(m.view(-1, D), order, offsets)
        Up = torch.addcmul(_point_sums(ctr, order // K, offsets), count, proj)
        gsum, gx = column_sum(Mc), column_sum(ctr, Mc).add_(column_sum(proj, Mp))
        dweight, dbias, a, bb, c = _backward_coefficients(gsum, gx, mean, invstd, weight, ctx.M, ctx.sync)
        dproj = torch.addcmul(Up.mul_(bb), Mp, a).addcmul_(count, c)
        dctr = torch.addcmul(Uc.mul_(bb), Mc, a).add_(c, alpha=K)
        return dproj, dctr, None, None, dweight, dbias, None, None


def _pairs_by_point(rows: torch.Tensor, P: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pairs (centre, neighbour) of each point, for sums over them by :func:`_point_sums`:
    the flat pair indices ``r K + k`` into ``rows [R, K]`` ordered by point ``[R K]``, each point's
    offset into that order ``[P]``, and its pair count ``[P]`` (points in no neighbourhood: 0)."""
    flat = rows.reshape(-1)
    order = torch.argsort(flat.int() if P < 2**31 else flat, stable=True)  # int32 sorts ~2x faster
    count = torch.bincount(flat, minlength=P)
    return order, count.cumsum(0) - count, count


def _point_sums(values: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Per-point sums ``[P, D]`` of ``values [n, D]`` (a row per pair, or per centre with centre
    indices in ``order``): each point sums the rows its bag of ``order`` lists
    (:func:`_pairs_by_point`). One ``embedding_bag``, a read-only gather parallel over the points:
    2-4x faster on a CPU than scattering the pairs with ``index_add_``."""
    return nn.functional.embedding_bag(order, values, offsets, mode="sum")


def _flat_rows(nbr_idx: torch.Tensor, N: int) -> torch.Tensor:
    """Neighbour indices ``[B, G, K]`` into ``N`` points per cloud as rows of the flattened
    ``[B * N, ...]`` point tensor: ``[B * G, K]``."""
    B = nbr_idx.shape[0]
    return (nbr_idx + torch.arange(B, device=nbr_idx.device).view(B, 1, 1) * N).flatten(0, 1)


def encode_train(proj: torch.Tensor, ctr: torch.Tensor, rows: torch.Tensor, w: torch.Tensor | None,
                 bn: nn.BatchNorm1d) -> torch.Tensor:
    """Eq. 4 in training mode, ``(relu(BN(proj_j + ctr_c)) + w) * w``, by
    :class:`_SpatialEncodingTrain`. Shapes: proj ``[P, D]`` (all points, flat), ctr ``[R, D]``
    (all centres, flat), rows ``[R, K]`` (:func:`_flat_rows`), w ``[R, K, D]`` (no gradient) or
    None -> ``[R, K, D]``."""
    out, mean, var, M = _SpatialEncodingTrain.apply(proj, ctr, rows, w, bn.weight, bn.bias, bn.eps, synced(bn))
    update_running_stats(bn, mean, var, M)
    return out


def residual_max_mean_pool(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``max_mean_pool(relu(y + x))`` over the neighbour axis: the end of a residual block and
    the pooling of an MLGA stage in one step. Shapes: ``[..., K, D]`` twice -> ``[..., D]``."""
    if torch.is_grad_enabled() and (y.requires_grad or x.requires_grad):
        K, D = y.shape[-2:]
        out = _ResidualReluPool.apply(y.reshape(-1, K, D), x.reshape(-1, K, D))
        return out.reshape(*y.shape[:-2], D)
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
               offset_norm: str = "std", block_rows: int | None = None,
               shift: torch.Tensor | None = None) -> Iterator[torch.Tensor]:
        """Eq. 4 for every neighbourhood, in blocks of ``block_rows`` consecutive centres of the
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
        rows, K = _flat_rows(nbr_idx, N), nbr_idx.shape[-1]
        proj, ctr = proj.reshape(B * N, D), ctr.reshape(-1, D)
        if kind == "table":
            src, factors = src.reshape(B * N, -1), tuple(f.reshape(-1, 1, D) for f in factors)
        elif kind == "offsets":
            src = src.flatten(0, 1)
        if fused_training(bn, rows.numel()) and not (kind == "offsets" and src.requires_grad):
            yield encode_train(proj, ctr, rows, self._weights(kind, src, factors, rows), bn)
            return
        fused = in_place_eval(bn.training)
        step = block_rows or rows.shape[0]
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
    #: neighbourhood is independent once the batch norms are folded).
    chunk_bytes = 1 << 21

    def _block_rows(self, K: int) -> int | None:
        """Centres per block in eval mode (None: all at once)."""
        if self.training or torch.is_grad_enabled():
            return None
        return max(1, self.chunk_bytes // (4 * K * self.cfg.out_dim))

    def _pool(self, f: torch.Tensor) -> torch.Tensor:
        """The residual blocks and the max + mean pooling: ``[..., K, D] -> [..., D]``."""
        if not len(self.blocks):
            return max_mean_pool(f)
        for block in self.blocks[:-1]:
            f = block(f)
        last = self.blocks[-1]
        if fused_training(last.inner.bn, f.numel() // f.shape[-1]) and last.outer.bn.training:
            K, D = f.shape[-2:]
            return residual_pool_train(last, f.reshape(-1, K, D)).reshape(*f.shape[:-2], D)
        return residual_max_mean_pool(last.branch(f), f)

    def _pool_(self, f: torch.Tensor) -> torch.Tensor:
        """:meth:`_pool` in eval mode without gradients, overwriting ``f [m, K, D]``, which holds
        the encodings plus the first block's outer bias (:meth:`ResidualBlock.accumulate_`)."""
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
                                        self._block_rows(nbr_idx.shape[-1]),
                                        self.blocks[0].outer_bias() if in_place else None)
        pool = self._pool_ if in_place else self._pool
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
