"""Basic channels-last layers: a linear layer with batch norm, and a residual MLP block.

Both compute the same mathematics as the 1x1 ``Conv`` + ``BatchNorm`` (+ ReLU) layers of the
authors' code, in a form that is cheaper on a CPU: in eval mode the batch norm is folded into the
linear layer (one ``addmm``); in training mode the batch statistics come from column sums, which
are several times faster than ``var_mean`` or ``native_batch_norm`` on channels-last data.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn


_CHUNK_BYTES = 1 << 20


def _row_chunks(x: torch.Tensor) -> range:
    """Row offsets of ``x [M, C]`` in blocks of about 1 MiB, so that temporaries stay in cache."""
    return range(0, x.shape[0], max(256, _CHUNK_BYTES // (x.element_size() * x.shape[1])))


class _TrainBatchNormAct(torch.autograd.Function):
    """Batch norm over the rows of ``x [M, C]`` with batch statistics, optionally followed by ReLU.

    Forward and backward each make one pass to memory per output, doing their elementwise work
    block by block in cache (the separate ``mul``/``sum``/``addcmul``/``relu`` passes of the
    unfused ops cost most of a training step on a CPU).
    """

    @staticmethod
    @torch.amp.custom_fwd(device_type="cuda", cast_inputs=torch.float32)
    def forward(ctx, x, weight, bias, eps, relu, sync):
        step = _row_chunks(x).step
        M, total = x.shape[0], x.sum(0)
        if sync:  # SyncBatchNorm: statistics over the rows of every rank
            total = torch.cat([total, total.new_tensor([M])])
            dist.all_reduce(total)
            total, M = total[:-1], float(total[-1])
        mean = total / M
        sumsq = torch.zeros_like(mean)
        for s in range(0, x.shape[0], step):  # two-pass variance: no cancellation when |mean| >> std
            blk = x[s:s + step] - mean
            sumsq += (blk * blk).sum(0)
        if sync:
            dist.all_reduce(sumsq)
        var = sumsq / M
        invstd = torch.rsqrt(var + eps)
        scale = weight * invstd
        shift = bias - mean * scale
        y = torch.empty_like(x)
        for s in range(0, x.shape[0], step):
            out = torch.addcmul(shift, x[s:s + step], scale, out=y[s:s + step])
            if relu:
                out.relu_()
        ctx.save_for_backward(x, y, mean, invstd, weight)
        ctx.relu, ctx.sync, ctx.M = relu, sync, M
        return y, mean, var, M

    @staticmethod
    @torch.amp.custom_bwd(device_type="cuda")
    def backward(ctx, grad, _grad_mean, _grad_var, _grad_m=None):
        x, y, mean, invstd, weight = ctx.saved_tensors
        M, step = ctx.M, _row_chunks(x).step
        if ctx.relu:
            grad = grad * (y > 0)
        gsum = grad.sum(0)
        gx = torch.zeros_like(mean)
        for s in range(0, x.shape[0], step):
            gx += (grad[s:s + step] * x[s:s + step]).sum(0)
        dweight, dbias = (gx - mean * gsum) * invstd, gsum  # this rank's share; DDP averages them
        if ctx.sync:  # the input gradient sees every rank's rows through the statistics
            sums = torch.cat([gsum, gx])
            dist.all_reduce(sums)
            gsum, gx = sums.split(len(gsum))
        a = weight * invstd
        b = -a * invstd * ((gx - mean * gsum) * invstd) / M
        c = -a * gsum / M - b * mean
        dx = torch.empty_like(x)
        for s in range(0, x.shape[0], step):
            torch.addcmul(c, grad[s:s + step], a, out=dx[s:s + step]).addcmul_(x[s:s + step], b)
        return dx, dweight, dbias, None, None, None


def batch_norm_rows(x: torch.Tensor, bn: nn.BatchNorm1d, relu: bool = False) -> torch.Tensor:
    """``bn`` (then ReLU if ``relu``) applied to ``x [M, C]``, statistics over the rows, updating
    running statistics in training mode exactly as ``nn.BatchNorm1d`` does. Returns ``[M, C]``.

    With ``bn`` marked by :func:`sync_batchnorm` and ``torch.distributed`` initialised, the
    statistics (and their gradients) are taken over the rows of every rank (SyncBatchNorm).
    """
    sync = getattr(bn, "_pointenet_sync", False) and dist.is_available() and dist.is_initialized()
    if not (bn.training and torch.is_grad_enabled()) or (x.shape[0] < 2 and not sync):
        y = bn(x)
        return y.relu_() if relu else y
    y, mean, var, M = _TrainBatchNormAct.apply(x, bn.weight, bn.bias, bn.eps, relu, sync)
    with torch.no_grad():
        bn.running_mean.lerp_(mean, bn.momentum)
        bn.running_var.lerp_(var * (M / (M - 1)), bn.momentum)
        bn.num_batches_tracked += 1
    return y


def sync_batchnorm(model: nn.Module, enabled: bool = True) -> nn.Module:
    """Mark (or unmark) every batch norm of ``model`` to use statistics over all ranks in
    distributed training (the fused training path of :func:`batch_norm_rows`). Returns ``model``."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m._pointenet_sync = enabled
    return model


def folded(linear: nn.Linear, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight ``[out, in]`` and bias ``[out]`` of ``bn(linear(x))`` with running statistics.

    Cached on ``bn`` until any of the tensors involved changes (their version counters), so chunked
    evaluation folds each layer once per weight update, not once per chunk.
    """
    # num_batches_tracked too: nn.BatchNorm's own kernel updates the running statistics without
    # bumping their version counters (e.g. a train-mode forward under no_grad), but not that one.
    tensors = (linear.weight, linear.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var,
               bn.num_batches_tracked)
    key = tuple((t.data_ptr(), t._version) if t is not None else None for t in tensors)
    cache = getattr(bn, "_pointenet_folded", None)
    if cache is not None and cache[0] == key and not torch.is_grad_enabled():
        return cache[1], cache[2]
    weight, bias = _fold(linear, bn)
    if not torch.is_grad_enabled():
        bn._pointenet_folded = (key, weight, bias)
    return weight, bias


def _fold(linear: nn.Linear, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    bias = bn.bias - bn.running_mean * scale
    if linear.bias is not None:
        bias = bias + linear.bias * scale
    return linear.weight * scale.unsqueeze(1), bias


class LinearBN(nn.Module):
    """Linear -> BatchNorm -> optional ReLU on channels-last tensors.

    Batch-norm statistics are taken over every leading dimension, as for the 1x1 convolutions of
    the authors' code. Shapes: ``[..., in_dim] -> [..., out_dim]``.
    """

    def __init__(self, in_dim: int, out_dim: int, bias: bool = False, act: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=bias)
        self.bn = nn.BatchNorm1d(out_dim)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        if self.bn.training:
            y = batch_norm_rows(self.linear(x), self.bn, relu=self.act)
        else:
            w, b = folded(self.linear, self.bn)
            y = torch.addmm(b, x, w.T)
            if self.act:
                y = y.relu_()
        return y.reshape(*shape, -1)


class ResidualBlock(nn.Module):
    """``relu(BN(W2 relu(BN(W1 x))) + x)`` with hidden width ``hidden``.

    The MLGA blocks use ``hidden = dim / 2`` with biases; the feature-propagation blocks
    ``hidden = dim`` with biases; the residual MAA tail ``hidden = dim`` without.

    Shapes: ``[..., dim] -> [..., dim]``.
    """

    def __init__(self, dim: int, hidden: int, bias: bool = True):
        super().__init__()
        self.inner = LinearBN(dim, hidden, bias=bias)
        self.outer = LinearBN(hidden, dim, bias=bias, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.outer(self.inner(x))
        return y.add_(x).relu_() if not torch.is_grad_enabled() else (y + x).relu_()
