"""Training-mode kernels of an MLGA stage (:class:`pointenet.nn.mge.MLGA`), as autograd functions.

- :class:`SpatialEncodingTrain`: eq. 4 with its batch norm for every neighbourhood, without
  storing the gathered pairs (:func:`encode_train`);
- :class:`ResidualPoolTrain`: the stage's last residual block and the max + mean pooling in one
  function (:func:`residual_pool_train`);
- :class:`ResidualReluPool`: the end of a residual block and the pooling
  (:func:`residual_relu_pool`).

Each recomputes its large intermediates block by block in cache rather than storing them
(:func:`~.blocks.block_rows`). Naming: ``R`` centres, ``K`` neighbours, ``D`` channels, ``P``
points; ``M`` is a row count of a batch norm, ``sumsq`` a sum of squared deviations.
"""

from __future__ import annotations

import torch
from torch import nn

from .batchnorm import (backward_coefficients, batch_stats, block_stats, bn_train_backward, bn_train_forward,
                        grad_stats, synced, update_running_stats)
from .blocks import block_rows, column_sum, product, relu_grad, weight_grad


def pool_block(z: torch.Tensor, out: torch.Tensor, peak: torch.Tensor) -> None:
    """Max + mean over ``K`` of one block ``z [m, K, D]`` (after the ReLU) into ``out [m, D]``,
    keeping the maxima in ``peak [m, D]`` for :func:`pool_block_grad` (no indices: ``max`` with
    indices costs 5-10x ``amax``)."""
    torch.add(torch.amax(z, 1, out=peak), z.mean(1), out=out)


def pool_block_grad(grad: torch.Tensor, z: torch.Tensor, peak: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Gradient of :func:`pool_block` of ``relu(z)`` with respect to ``z [m, K, D]`` (before the
    ReLU), from the pooled gradient ``grad [m, D]``, written into ``out``: ``1/K`` everywhere plus
    the pooled gradient at the maxima (found again by equality; exact ties share it equally, as
    ``torch.amax``'s own backward does), masked by the ReLU."""
    g = grad.unsqueeze(1)
    top = torch.eq(z, peak.unsqueeze(1), out=out)
    torch.addcmul(g / z.shape[1], top, g / top.sum(1, keepdim=True).clamp_min_(1), out=top)
    return relu_grad(top, z, out=out)


class ResidualReluPool(torch.autograd.Function):
    """``max_mean_pool(relu(y + x))`` over ``K`` for ``y, x [R, K, D]`` (training path).

    The sum, ReLU and pooling run block by block in cache and ``relu(y + x)`` is never stored;
    the backward rebuilds each block's gradient (:func:`pool_block_grad`) in cache and writes it
    once. The same gradient goes to ``y`` and ``x``.
    """

    @staticmethod
    def forward(ctx, y, x):
        R, K, D = y.shape
        step = block_rows(y.element_size() * K * D)
        out, peak = y.new_empty(R, D), y.new_empty(R, D)
        for s in range(0, R, step):
            blk = slice(s, s + step)
            pool_block((y[blk] + x[blk]).relu_(), out[blk], peak[blk])
        ctx.save_for_backward(y, x, peak)
        ctx.step = step
        return out

    @staticmethod
    def backward(ctx, grad):
        y, x, peak = ctx.saved_tensors
        dy = torch.empty_like(y)
        for s in range(0, y.shape[0], ctx.step):
            blk = slice(s, s + ctx.step)
            pool_block_grad(grad[blk], y[blk] + x[blk], peak[blk], dy[blk])
        return dy, dy


def residual_relu_pool(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``max_mean_pool(relu(y + x))`` over the neighbour axis by :class:`ResidualReluPool`, with
    gradients to both. Shapes: ``[..., K, D]`` twice -> ``[..., D]``."""
    K, D = y.shape[-2:]
    return ResidualReluPool.apply(y.reshape(-1, K, D), x.reshape(-1, K, D)).reshape(*y.shape[:-2], D)


class ResidualPoolTrain(torch.autograd.Function):
    """Training path of a stage's last residual block and its pooling in one function:
    ``max_mean_pool(relu(BN2(W2 relu(BN1(W1 x + b1)) + b2) + x))`` over ``K``, batch statistics.

    The outer batch norm's output and the residual sum are never stored: they are recomputed
    block by block in cache, in forward (pooling) and backward (where the ReLU mask, the pooled
    gradient and the batch-norm coefficients meet; :func:`pool_block`, :func:`pool_block_grad`).
    The input gradient is the residual's gradient with the inner product's ``dh1 W1`` accumulated
    into it in place (no sum of two gradient tensors).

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
        y1, mean1, var1, inv1, M1 = bn_train_forward(h1, g1, beta1, eps[0], True, sync[0])
        h2 = product(y1, w2).view(R, K, D)
        step = block_rows(h2.element_size() * K * D)
        blocks = [slice(s, s + step) for s in range(0, R, step)]
        total, sumsq, M2 = block_stats(h2[b].view(-1, D) for b in blocks)
        mean2, var2, inv2, M2 = batch_stats(total, sumsq, M2, eps[1], sync[1])
        scale2 = g2 * inv2
        shift2 = beta2 - mean2 * scale2
        out, peak = x.new_empty(R, D), x.new_empty(R, D)
        for b in blocks:
            pool_block(torch.addcmul(shift2, h2[b], scale2).add_(x[b]).relu_(), out[b], peak[b])
        ctx.save_for_backward(x, w1, h1, y1, mean1, inv1, g1, w2, h2, peak, mean2, inv2, g2, scale2, shift2)
        ctx.blocks, ctx.M, ctx.sync, ctx.bias = blocks, (M1, M2), sync, (b1 is not None, b2 is not None)
        mean1, mean2 = (m if b is None else m + b for m, b in ((mean1, b1), (mean2, b2)))
        ctx.mark_non_differentiable(mean1, var1, mean2, var2)
        return out, mean1, var1, M1, mean2, var2, M2

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad, *_unused):
        x, w1, h1, y1, mean1, inv1, g1, w2, h2, peak, mean2, inv2, g2, scale2, shift2 = ctx.saved_tensors
        D = x.shape[-1]
        dx, dh2 = torch.empty_like(x), torch.empty_like(h2)
        # d loss / d (BN2 output + x), the residual's gradient, into dx
        gsum, gx = grad_stats((pool_block_grad(grad[b], torch.addcmul(shift2, h2[b], scale2).add_(x[b]),
                                                 peak[b], dx[b]).view(-1, D), h2[b].view(-1, D))
                               for b in ctx.blocks)
        dg2, dbeta2, a, bb, c = backward_coefficients(gsum, gx, mean2, inv2, g2, ctx.M[1], ctx.sync[1])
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


def residual_pool_train(block: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``max_mean_pool(block(x))`` over ``K`` in training mode by :class:`ResidualPoolTrain`, for a
    :class:`~pointenet.nn.layers.ResidualBlock` ``block``. Shapes: ``[R, K, D] -> [R, D]``."""
    (l1, bn1), (l2, bn2) = (block.inner.linear, block.inner.bn), (block.outer.linear, block.outer.bn)
    out, mean1, var1, M1, mean2, var2, M2 = ResidualPoolTrain.apply(
        x, l1.weight, l1.bias, bn1.weight, bn1.bias, l2.weight, l2.bias, bn2.weight, bn2.bias,
        (bn1.eps, bn2.eps), (synced(bn1), synced(bn2)))
    update_running_stats(bn1, mean1, var1, M1)
    update_running_stats(bn2, mean2, var2, M2)
    return out


def pair_stats(proj: torch.Tensor, ctr: torch.Tensor, rows: torch.Tensor, rtol: float = 1e-2):
    """Column sums and sums of squared deviations of ``u = proj_j + ctr_c`` over every pair
    (centre ``c``, neighbour ``j``) without forming the pairs: ``(total [D], sumsq [D], R K)``, or
    None where the shortcut would lose digits.

    With ``a = proj - mean(proj)``, ``b = ctr - mean(ctr)`` and each centre's neighbour sums
    ``S_c = sum_j a_j``, ``T_c = sum_j a_j^2`` (one ``embedding_bag`` over ``[a, a^2]``, read
    only), ``sum (a_j + b_c)^2 = sum_c (T_c + 2 b_c S_c + K b_c^2)``, combined in float64. That
    sum has cancelled when ``sumsq`` is small next to ``sum T + K sum b^2`` (``a`` and ``b`` opposed:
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
    sumsq = terms + 2 * (b * S).sum(0) - total.square() / n
    if bool((sumsq < rtol * terms).any()):
        return None
    total = total + n * (shift_a + shift_b).double()
    return total.to(proj.dtype), sumsq.to(proj.dtype), n


class SpatialEncodingTrain(torch.autograd.Function):
    """Training path of eq. 4: ``(relu(BN(proj_j + ctr_c)) + w) * w`` for every neighbour ``j`` of
    every centre ``c``, batch statistics over all neighbours.

    The gathered, summed and normalised neighbourhood tensors are never stored: each block of
    centres is gathered from the (small) per-point projections, summed, normalised and weighted
    in cache, in forward and again in backward, which writes each block's gradient once and sums
    it per point at the end (:func:`point_sums`). Only the output is written in forward (the
    input ``w`` is read). The batch statistics come from per-centre neighbour sums
    (:func:`pair_stats`), and then the backward needs one sweep (:meth:`_one_sweep`); where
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
        stats = pair_stats(proj, ctr, rows)
        total, sumsq, M = stats if stats is not None else block_stats(summed(b).view(-1, D) for b in blocks)
        mean, var, invstd, M = batch_stats(total, sumsq, M, eps, sync)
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
            return SpatialEncodingTrain._one_sweep(ctx, proj, ctr, rows, masked, mean, invstd, weight)
        def pairs():  # (d out / d BN-input, BN input) per block, in cache
            for b in ctx.blocks:
                u = ctx.summed(b)
                yield masked(b, u).view(-1, D), u.view(-1, D)
        gsum, gx = grad_stats(pairs())
        dweight, dbias, a, bb, c = backward_coefficients(gsum, gx, mean, invstd, weight, ctx.M, ctx.sync)
        du, dctr = proj.new_empty(*rows.shape, D), torch.empty_like(ctr)
        for b in ctx.blocks:
            u = ctx.summed(b)
            torch.addcmul(c, masked(b, u), a, out=du[b]).addcmul_(u, bb)
            torch.sum(du[b], 1, out=dctr[b])
        order, offsets, _ = pairs_by_point(rows, proj.shape[0])
        return point_sums(du.view(-1, D), order, offsets), dctr, None, None, dweight, dbias, None, None

    @staticmethod
    def _one_sweep(ctx, proj, ctr, rows, masked, mean, invstd, weight):
        """The backward in one sweep (where the forward's :func:`pair_stats` held, so ``proj`` and
        ``ctr`` do not cancel): the input gradient ``du = c + a m + b u`` is affine in the masked
        gradient ``m`` and ``u = proj_j + ctr_c``, so its sums per point (``dproj``) and per centre
        (``dctr``) follow from those of ``m`` and ``u``, and so do ``sum(m)`` and
        ``sum(m u) = sum_c ctr_c m_c + sum_p proj_p m_p`` (``m_c``, ``m_p``: sums of ``m`` per
        centre and per point); the sweep makes each block's ``u`` and
        ``m`` once and reduces them, instead of once for the statistics and again for ``du``."""
        K, D = rows.shape[1], proj.shape[1]
        m = proj.new_empty(*rows.shape, D)
        m_ctr, u_ctr = torch.empty_like(ctr), torch.empty_like(ctr)  # sums of m and u per centre
        for b in ctx.blocks:
            u = ctx.summed(b)
            torch.sum(masked(b, u, out=m[b]), 1, out=m_ctr[b])
            torch.sum(u, 1, out=u_ctr[b])
        # and per point: u's from the point's count and the centres it neighbours (no pass over u)
        order, offsets, count = pairs_by_point(rows, proj.shape[0])
        count = count.to(proj.dtype).unsqueeze(1)
        m_pt = point_sums(m.view(-1, D), order, offsets)
        u_pt = torch.addcmul(point_sums(ctr, order // K, offsets), count, proj)
        gsum, gx = column_sum(m_ctr), column_sum(ctr, m_ctr).add_(column_sum(proj, m_pt))
        dweight, dbias, a, bb, c = backward_coefficients(gsum, gx, mean, invstd, weight, ctx.M, ctx.sync)
        dproj = torch.addcmul(u_pt.mul_(bb), m_pt, a).addcmul_(count, c)
        dctr = torch.addcmul(u_ctr.mul_(bb), m_ctr, a).add_(c, alpha=K)
        return dproj, dctr, None, None, dweight, dbias, None, None


def pairs_by_point(rows: torch.Tensor, P: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pairs (centre, neighbour) of each point, for sums over them by :func:`point_sums`:
    the flat pair indices ``r K + k`` into ``rows [R, K]`` ordered by point ``[R K]``, each point's
    offset into that order ``[P]``, and its pair count ``[P]`` (points in no neighbourhood: 0)."""
    flat = rows.reshape(-1)
    order = torch.argsort(flat.int() if P < 2**31 else flat, stable=True)  # int32 sorts ~2x faster
    count = torch.bincount(flat, minlength=P)
    return order, count.cumsum(0) - count, count


def point_sums(values: torch.Tensor, order: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Per-point sums ``[P, D]`` of ``values [n, D]`` (a row per pair, or per centre with centre
    indices in ``order``): each point sums the rows its bag of ``order`` lists
    (:func:`pairs_by_point`). One ``embedding_bag``, a read-only gather parallel over the points:
    2-4x faster on a CPU than scattering the pairs with ``index_add_``."""
    return nn.functional.embedding_bag(order, values, offsets, mode="sum")


def flat_rows(nbr_idx: torch.Tensor, N: int) -> torch.Tensor:
    """Neighbour indices ``[B, G, K]`` into ``N`` points per cloud as rows of the flattened
    ``[B * N, ...]`` point tensor: ``[B * G, K]``."""
    B = nbr_idx.shape[0]
    return (nbr_idx + torch.arange(B, device=nbr_idx.device).view(B, 1, 1) * N).flatten(0, 1)


def encode_train(proj: torch.Tensor, ctr: torch.Tensor, rows: torch.Tensor, w: torch.Tensor | None,
                 bn: nn.BatchNorm1d) -> torch.Tensor:
    """Eq. 4 in training mode, ``(relu(BN(proj_j + ctr_c)) + w) * w``, by
    :class:`SpatialEncodingTrain`. Shapes: proj ``[P, D]`` (all points, flat), ctr ``[R, D]``
    (all centres, flat), rows ``[R, K]`` (:func:`flat_rows`), w ``[R, K, D]`` (no gradient) or
    None -> ``[R, K, D]``."""
    out, mean, var, M = SpatialEncodingTrain.apply(proj, ctr, rows, w, bn.weight, bn.bias, bn.eps, synced(bn))
    update_running_stats(bn, mean, var, M)
    return out

