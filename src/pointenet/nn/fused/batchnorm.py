"""Batch norm with batch statistics over the rows of ``[M, C]`` tensors, fused for a CPU.

Forward and backward make one pass to memory per output and do their elementwise work block by
block in cache (:data:`~.blocks.TRAIN_BLOCK_BYTES`); the statistics come from column sums, several
times faster than ``var_mean`` or ``native_batch_norm`` on channels-last data, and are merged
block by block without cancellation. Marked batch norms (:func:`sync_batchnorm`) take their
statistics over every rank (SyncBatchNorm).

Naming: ``M`` is a row count, ``total`` a column sum, ``sumsq`` a column sum of squared
deviations from the mean.
"""

from __future__ import annotations

from typing import Iterable

import torch
import torch.distributed as dist
from torch import nn

from .blocks import column_sum, relu_grad, row_chunks

#: Attribute set on a batch norm by :func:`sync_batchnorm`.
SYNC_ATTR = "_pointenet_sync"


def block_stats(blocks: Iterable[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``(total, sumsq, M)``: column sums, sums of squared deviations from the column means, and
    row count of the row blocks ``[m, C]`` of one tensor, in one pass: each block's own
    statistics (in cache), merged exactly, ``sumsq = sum_b [sumsq_b + m_b (mean_b - mean)^2]``,
    so there is no cancellation when ``|mean| >> std``."""
    sums, squares, counts = [], [], []
    for blk in blocks:
        m, bsum = blk.shape[0], column_sum(blk)
        dev = blk - bsum / m
        sums.append(bsum)
        squares.append(column_sum(dev.mul_(dev)))
        counts.append(m)
    sums, M = torch.stack(sums), sum(counts)
    total = sums.sum(0)
    m = torch.tensor(counts, dtype=sums.dtype, device=sums.device).unsqueeze(1)
    spread = (sums / m - total / M).square_().mul_(m).sum(0)
    return total, torch.stack(squares).sum(0) + spread, M


def batch_stats(total: torch.Tensor, sumsq: torch.Tensor, M: int, eps: float, sync: bool):
    """Mean, biased variance, inverse std and row count from :func:`block_stats`, over the rows
    of every rank when ``sync`` (SyncBatchNorm; the variance merged exactly as well)."""
    mean = total / M
    if sync:
        local_mean, local_rows = mean, M
        total = torch.cat([total, total.new_tensor([M])])
        dist.all_reduce(total)
        total, M = total[:-1], float(total[-1])
        mean = total / M
        sumsq = sumsq + local_rows * (local_mean - mean) ** 2
        dist.all_reduce(sumsq)
    var = sumsq / M
    return mean, var, torch.rsqrt(var + eps), M


def grad_stats(pairs: Iterable[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """``gsum = sum(g)`` and ``gx = sum(g * x)`` over the rows of the row blocks ``(g, x)``
    (``[m, C]`` each, computed block by block in cache by the caller's generator): the inputs of
    :func:`backward_coefficients`."""
    gsum = gx = None
    for g, x in pairs:
        s, t = column_sum(g), column_sum(g, x)
        gsum, gx = (s, t) if gsum is None else (gsum.add_(s), gx.add_(t))
    return gsum, gx


def backward_coefficients(gsum, gx, mean, invstd, weight, M, sync):
    """Batch-norm backward from ``gsum = sum(g)`` and ``gx = sum(g * x)`` over the ``M`` rows:
    parameter gradients (this rank's share; DDP averages them) and ``a, b, c`` with
    ``dx = c + g a + x b``."""
    dweight, dbias = (gx - mean * gsum) * invstd, gsum
    if sync:  # the input gradient sees every rank's rows through the statistics
        sums = torch.cat([gsum, gx])
        dist.all_reduce(sums)
        gsum, gx = sums.split(len(gsum))
    a = weight * invstd
    b = -a * invstd * ((gx - mean * gsum) * invstd) / M
    c = -a * gsum / M - b * mean
    return dweight, dbias, a, b, c


def bn_train_forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float, relu: bool,
                     sync: bool):
    """Batch norm of ``x [M, C]`` with batch statistics (then ReLU if ``relu``), block by block in
    cache: ``(y [M, C], mean, var, invstd, M)``."""
    chunks = row_chunks(x)
    total, sumsq, M = block_stats(x[s:s + chunks.step] for s in chunks)
    mean, var, invstd, M = batch_stats(total, sumsq, M, eps, sync)
    scale = weight * invstd
    shift = bias - mean * scale
    y = torch.empty_like(x)
    for s in chunks:
        out = torch.addcmul(shift, x[s:s + chunks.step], scale, out=y[s:s + chunks.step])
        if relu:
            out.relu_()
    return y, mean, var, invstd, M


def bn_train_backward(grad: torch.Tensor, x: torch.Tensor, y: torch.Tensor, mean: torch.Tensor,
                      invstd: torch.Tensor, weight: torch.Tensor, M: float, relu: bool, sync: bool,
                      out: torch.Tensor | None = None):
    """Backward of :func:`bn_train_forward` (``y`` its output, for the ReLU mask), two passes
    block by block in cache: ``(dx [M, C], dweight, dbias)``; ``out`` may be ``grad`` itself."""
    chunks = row_chunks(x)
    dx = torch.empty_like(x) if out is None else out
    blocks = [slice(s, s + chunks.step) for s in chunks]
    # the masked gradient goes to dx's rows first, then is overwritten there
    gsum, gx = grad_stats((relu_grad(grad[b], y[b], out=dx[b]) if relu else grad[b], x[b]) for b in blocks)
    dweight, dbias, a, b, c = backward_coefficients(gsum, gx, mean, invstd, weight, M, sync)
    for blk in blocks:
        torch.addcmul(c, dx[blk] if relu else grad[blk], a, out=dx[blk]).addcmul_(x[blk], b)
    return dx, dweight, dbias


class TrainBatchNormAct(torch.autograd.Function):
    """Batch norm over the rows of ``x [M, C]`` with batch statistics, optionally followed by ReLU.

    Forward and backward each make one pass to memory per output, doing their elementwise work
    block by block in cache (the separate ``mul``/``sum``/``addcmul``/``relu`` passes of the
    unfused ops cost most of a training step on a CPU).
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, x, weight, bias, eps, relu, sync):
        y, mean, var, invstd, M = bn_train_forward(x, weight, bias, eps, relu, sync)
        ctx.save_for_backward(x, y, mean, invstd, weight)
        ctx.relu, ctx.sync, ctx.M = relu, sync, M
        return y, mean, var, M

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad, _grad_mean, _grad_var, _grad_m=None):
        x, y, mean, invstd, weight = ctx.saved_tensors
        dx, dweight, dbias = bn_train_backward(grad, x, y, mean, invstd, weight, ctx.M, ctx.relu, ctx.sync)
        return dx, dweight, dbias, None, None, None


def batch_norm_rows(x: torch.Tensor, bn: nn.BatchNorm1d, relu: bool = False) -> torch.Tensor:
    """``bn`` (then ReLU if ``relu``) applied to ``x [M, C]``, statistics over the rows, updating
    running statistics in training mode exactly as ``nn.BatchNorm1d`` does. Returns ``[M, C]``.

    With ``bn`` marked by :func:`sync_batchnorm` and ``torch.distributed`` initialised, the
    statistics (and their gradients) are taken over the rows of every rank (SyncBatchNorm).
    """
    if not fused_training(bn, x.shape[0]):
        y = bn(x)
        return y.relu_() if relu else y
    y, mean, var, M = TrainBatchNormAct.apply(x, bn.weight, bn.bias, bn.eps, relu, synced(bn))
    update_running_stats(bn, mean, var, M)
    return y


def synced(bn: nn.BatchNorm1d) -> bool:
    """Whether ``bn`` takes its statistics over every rank (see :func:`sync_batchnorm`)."""
    return getattr(bn, SYNC_ATTR, False) and dist.is_available() and dist.is_initialized()


def fused_training(bn: nn.BatchNorm1d, rows: int) -> bool:
    """Whether ``bn`` over ``rows`` rows takes the fused training path (batch statistics with
    gradients; a single row is left to ``nn.BatchNorm1d``'s own error unless synced)."""
    return bn.training and torch.is_grad_enabled() and (rows >= 2 or synced(bn))


def update_running_stats(bn: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, M: float) -> None:
    """Running statistics updated exactly as ``nn.BatchNorm1d`` does (unbiased variance of ``M``
    rows)."""
    with torch.no_grad():
        bn.running_mean.lerp_(mean, bn.momentum)
        bn.running_var.lerp_(var * (M / (M - 1)), bn.momentum)
        bn.num_batches_tracked += 1


def sync_batchnorm(model: nn.Module, enabled: bool = True) -> nn.Module:
    """Mark (or unmark) every batch norm of ``model`` to use statistics over all ranks in
    distributed training (the fused training path of :func:`batch_norm_rows`). Returns ``model``."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            setattr(m, SYNC_ATTR, enabled)
    return model
