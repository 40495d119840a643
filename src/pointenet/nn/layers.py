"""Basic channels-last layers: a linear layer with batch norm, and a residual MLP block.

Both compute the same mathematics as the 1x1 ``Conv`` + ``BatchNorm`` (+ ReLU) layers of the
authors' code, in a form that is cheaper on a CPU: in eval mode the batch norm is folded into the
linear layer (one ``addmm``); in training mode the batch statistics come from column sums, which
are several times faster than ``var_mean`` or ``native_batch_norm`` on channels-last data.
"""

from __future__ import annotations

import torch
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
    def forward(ctx, x, weight, bias, eps, relu):
        M, step = x.shape[0], _row_chunks(x).step
        mean = x.sum(0) / M
        sumsq = torch.zeros_like(mean)
        for s in range(0, M, step):  # two-pass variance: no cancellation when |mean| >> std
            blk = x[s:s + step] - mean
            sumsq += (blk * blk).sum(0)
        var = sumsq / M
        invstd = torch.rsqrt(var + eps)
        scale = weight * invstd
        shift = bias - mean * scale
        y = torch.empty_like(x)
        for s in range(0, M, step):
            out = torch.addcmul(shift, x[s:s + step], scale, out=y[s:s + step])
            if relu:
                out.relu_()
        ctx.save_for_backward(x, y, mean, invstd, weight)
        ctx.relu = relu
        return y, mean, var

    @staticmethod
    def backward(ctx, grad, _grad_mean, _grad_var):
        x, y, mean, invstd, weight = ctx.saved_tensors
        M, step = x.shape[0], _row_chunks(x).step
        if ctx.relu:
            grad = grad * (y > 0)
        gsum = grad.sum(0)
        gx = torch.zeros_like(mean)
        for s in range(0, M, step):
            gx += (grad[s:s + step] * x[s:s + step]).sum(0)
        dweight = (gx - mean * gsum) * invstd
        a = weight * invstd
        b = -a * invstd * dweight / M
        c = -a * gsum / M - b * mean
        dx = torch.empty_like(x)
        for s in range(0, M, step):
            torch.addcmul(c, grad[s:s + step], a, out=dx[s:s + step]).addcmul_(x[s:s + step], b)
        return dx, dweight, gsum, None, None


def batch_norm_rows(x: torch.Tensor, bn: nn.BatchNorm1d, relu: bool = False) -> torch.Tensor:
    """``bn`` (then ReLU if ``relu``) applied to ``x [M, C]``, statistics over the rows, updating
    running statistics in training mode exactly as ``nn.BatchNorm1d`` does. Returns ``[M, C]``."""
    if not (bn.training and torch.is_grad_enabled()) or x.shape[0] < 2:
        y = bn(x)
        return y.relu_() if relu else y
    y, mean, var = _TrainBatchNormAct.apply(x, bn.weight, bn.bias, bn.eps, relu)
    with torch.no_grad():
        M = x.shape[0]
        bn.running_mean.lerp_(mean, bn.momentum)
        bn.running_var.lerp_(var * (M / (M - 1)), bn.momentum)
        bn.num_batches_tracked += 1
    return y


def folded(linear: nn.Linear, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight ``[out, in]`` and bias ``[out]`` of ``bn(linear(x))`` with running statistics.

    Cached on ``bn`` until any of the tensors involved changes (their version counters), so chunked
    evaluation folds each layer once per weight update, not once per chunk.
    """
    tensors = (linear.weight, linear.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var)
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
