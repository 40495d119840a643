"""Basic channels-last layers: a linear layer with batch norm, and a residual MLP block.

Both compute the same mathematics as the 1x1 ``Conv`` + ``BatchNorm`` (+ ReLU) layers of the
authors' code, in a form that is cheaper on a CPU: in eval mode the batch norm is folded into the
linear layer (one ``addmm``); in training mode the batch statistics come from column sums, which
are several times faster than ``var_mean`` or ``native_batch_norm`` on channels-last data.
"""

from __future__ import annotations

from typing import Iterable

import torch
import torch.distributed as dist
from torch import nn

from ..ops._checks import tracing


#: Bytes per block of the fused training functions' block-by-block passes: 4 MiB (L3-resident;
#: 1.07-1.10x faster steps than 1 MiB on the project's AMD CPU, docs/performance.md, session 8).
_CHUNK_BYTES = 1 << 22


def block_rows(row_bytes: int) -> int:
    """Rows of ``row_bytes`` bytes each that make one in-cache block of ``_CHUNK_BYTES`` (at least 1)."""
    return max(1, _CHUNK_BYTES // row_bytes)


def _row_chunks(x: torch.Tensor) -> range:
    """Row offsets of ``x [M, C]`` in blocks of ``_CHUNK_BYTES``, so that temporaries stay in cache."""
    return range(0, x.shape[0], max(256, block_rows(x.element_size() * x.shape[1])))


def in_place_eval(training: bool) -> bool:
    """Whether a module may overwrite its own intermediates: eval mode, no gradients, and no
    trace or export (whose graphs must record plain ops, no ``out=`` buffers)."""
    return not (training or torch.is_grad_enabled() or tracing())


def relu_grad(grad: torch.Tensor, x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``grad`` where ``x > 0``, else 0: the backward of ReLU at ``x`` (or at its output), in one
    kernel (a boolean mask times ``grad`` costs a comparison, a dtype copy and a product);
    written into ``out`` if given."""
    if out is None:
        return torch.ops.aten.threshold_backward(grad, x, 0)
    return torch.ops.aten.threshold_backward.grad_input(grad, x, 0, grad_input=out)


def column_sum(x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over the rows of ``x [M, ...]`` (of ``x * y`` if ``y`` is given): ``[...]``.

    On a CPU with ``T > 1`` threads, as ``T`` sums over consecutive row ranges, then their sum:
    the blocks summed here were just written by an elementwise op that split them across the
    threads the same way, so each thread sums the rows already in its own cache. A plain
    ``sum(0)`` splits the work differently and first moves the block between the cores: 3-5x
    slower on a 1 MiB block (docs/performance.md, session 8). Both are cascade sums, which keep
    the statistics of rows with ``|mean| >> std`` accurate (unlike BLAS's ``1^T x``)."""
    if y is not None:
        x = x * y
    parts, M = torch.get_num_threads(), x.shape[0]
    if x.device.type != "cpu" or parts < 2 or M < 2 * parts or not x.is_contiguous():
        return x.sum(0)
    rows = M - M % parts
    total = x[:rows].view(parts, rows // parts, *x.shape[1:]).sum(1).sum(0)
    return total if rows == M else total.add_(x[rows:].sum(0))


#: Whether :func:`product` may use oneDNN's fp32 matmul (``torch.ops.mkldnn._linear_pointwise``,
#: the kernel behind PyTorch's own fused CPU linears); False makes it a plain ``mm``.
ONEDNN_PRODUCTS = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def product(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x @ w.T`` for rows ``x [M, in]`` and a weight ``w [out, in]`` (any strides): ``[M, out]``.

    On a CPU, in float32, through oneDNN's matmul where PyTorch has it: on the tall, narrow
    products of whole neighbourhood tensors it ran 1.2-1.8x faster than ``mm`` (MKL) on this
    project's AMD CPU (docs/performance.md); results equal to rounding. Not differentiable:
    for use inside the fused training functions."""
    if ONEDNN_PRODUCTS and x.device.type == "cpu" and x.dtype == torch.float32 and not tracing():
        return torch.ops.mkldnn._linear_pointwise(x, w, None, "none", [], "")
    return x @ w.T


def weight_grad(g: torch.Tensor, x: torch.Tensor, groups: int = 8) -> torch.Tensor:
    """``g^T x`` for row gradients ``g [M, out]`` and inputs ``x [M, in]``: the weight gradient
    ``[out, in]`` of ``x @ W^T``.

    On a CPU in float32, as ``groups`` products over consecutive row ranges (one ``bmm``) and
    their sum: for the tall, narrow whole-tensor products of the training functions, 1.05-1.45x
    faster than one ``mm``, whose split of the long inner dimension is costly
    (docs/performance.md, session 8). Not differentiable."""
    M = g.shape[0]
    if g.device.type != "cpu" or g.dtype != torch.float32 or M % groups or M < 256 * groups:
        return g.T @ x
    return torch.bmm(g.view(groups, M // groups, -1).transpose(1, 2), x.view(groups, M // groups, -1)).sum(0)


def _block_stats(blocks: Iterable[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Column sums, sums of squared deviations from the column means, and row count of the row
    blocks ``[m, C]`` of one tensor, in one pass: each block's own statistics (in cache), merged
    exactly, ``sum_b [M2_b + m_b (mean_b - mean)^2]``, so there is no cancellation when
    ``|mean| >> std``."""
    sums, squares, counts = [], [], []
    for blk in blocks:
        m, bsum = blk.shape[0], column_sum(blk)
        dev = blk - bsum / m
        sums.append(bsum)
        squares.append(column_sum(dev.mul_(dev)))
        counts.append(m)
    sums, n = torch.stack(sums), sum(counts)
    total = sums.sum(0)
    m = torch.tensor(counts, dtype=sums.dtype, device=sums.device).unsqueeze(1)
    spread = (sums / m - total / n).square_().mul_(m).sum(0)
    return total, torch.stack(squares).sum(0) + spread, n


def _batch_stats(total: torch.Tensor, sumsq: torch.Tensor, M: int, eps: float, sync: bool):
    """Mean, biased variance, inverse std and row count from :func:`_block_stats`, over the rows of
    every rank when ``sync`` (SyncBatchNorm; the variance merged exactly as well)."""
    mean = total / M
    if sync:
        local_mean, local_m = mean, M
        total = torch.cat([total, total.new_tensor([M])])
        dist.all_reduce(total)
        total, M = total[:-1], float(total[-1])
        mean = total / M
        sumsq = sumsq + local_m * (local_mean - mean) ** 2
        dist.all_reduce(sumsq)
    var = sumsq / M
    return mean, var, torch.rsqrt(var + eps), M


def _grad_stats(pairs: Iterable[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """``gsum = sum(g)`` and ``gx = sum(g * x)`` over the rows of the row blocks ``(g, x)``
    (``[m, C]`` each, computed block by block in cache by the caller's generator): the inputs of
    :func:`_backward_coefficients`."""
    gsum = gx = None
    for g, x in pairs:
        s, t = column_sum(g), column_sum(g, x)
        gsum, gx = (s, t) if gsum is None else (gsum.add_(s), gx.add_(t))
    return gsum, gx


def _backward_coefficients(gsum, gx, mean, invstd, weight, M, sync):
    """Batch-norm backward from ``gsum = sum(g)`` and ``gx = sum(g * x)`` over the rows: parameter
    gradients (this rank's share; DDP averages them) and ``a, b, c`` with ``dx = c + g a + x b``."""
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
    chunks = _row_chunks(x)
    total, sumsq, M = _block_stats(x[s:s + chunks.step] for s in chunks)
    mean, var, invstd, M = _batch_stats(total, sumsq, M, eps, sync)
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
    chunks = _row_chunks(x)
    dx = torch.empty_like(x) if out is None else out
    blocks = [slice(s, s + chunks.step) for s in chunks]
    # the masked gradient goes to dx's rows first, then is overwritten there
    gsum, gx = _grad_stats((relu_grad(grad[b], y[b], out=dx[b]) if relu else grad[b], x[b]) for b in blocks)
    dweight, dbias, a, b, c = _backward_coefficients(gsum, gx, mean, invstd, weight, M, sync)
    for blk in blocks:
        torch.addcmul(c, dx[blk] if relu else grad[blk], a, out=dx[blk]).addcmul_(x[blk], b)
    return dx, dweight, dbias


class _TrainBatchNormAct(torch.autograd.Function):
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
    y, mean, var, M = _TrainBatchNormAct.apply(x, bn.weight, bn.bias, bn.eps, relu, synced(bn))
    update_running_stats(bn, mean, var, M)
    return y


def synced(bn: nn.BatchNorm1d) -> bool:
    """Whether ``bn`` takes its statistics over every rank (see :func:`sync_batchnorm`)."""
    return getattr(bn, "_pointenet_sync", False) and dist.is_available() and dist.is_initialized()


def fused_training(bn: nn.BatchNorm1d, rows: int) -> bool:
    """Whether ``bn`` over ``rows`` rows takes the fused training path (batch statistics with
    gradients; a single row is left to ``nn.BatchNorm1d``'s own error unless synced)."""
    return bn.training and torch.is_grad_enabled() and (rows >= 2 or synced(bn))


def update_running_stats(bn: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, M: float) -> None:
    """Running statistics updated exactly as ``nn.BatchNorm1d`` does (unbiased variance)."""
    with torch.no_grad():
        bn.running_mean.lerp_(mean, bn.momentum)
        bn.running_var.lerp_(var * (M / (M - 1)), bn.momentum)
        bn.num_batches_tracked += 1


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

    def branch(self, x: torch.Tensor) -> torch.Tensor:
        """The block without its residual sum and final ReLU: ``BN(W2 relu(BN(W1 x)))``."""
        return self.outer(self.inner(x))

    def outer_bias(self) -> torch.Tensor:
        """The outer layer's folded bias ``b2`` (eval mode), which :meth:`accumulate_` expects
        added to its input when ``shifted``."""
        return folded(self.outer.linear, self.outer.bn)[1]

    def accumulate_(self, x: torch.Tensor, shifted: bool = False) -> torch.Tensor:
        """``branch(x) + x`` (the block before its final ReLU) written over ``x [M, dim]``: eval
        mode without gradients only.

        The sum costs no pass of its own: with ``x + b2`` in the buffer (``shifted``: the caller
        wrote it so; otherwise added here), the inner layer takes the bias ``b1 - W1 b2`` and the
        outer product accumulates into the buffer in place (``addmm_``: no bias copy, no add).
        """
        w1, b1 = folded(self.inner.linear, self.inner.bn)
        w2, b2 = folded(self.outer.linear, self.outer.bn)
        cache = getattr(self, "_pointenet_shifted", None)
        if cache is None or cache[0] is not b1 or cache[1] is not w1 or cache[2] is not b2:
            cache = (b1, w1, b2, torch.addmv(b1, w1, b2, alpha=-1))
            self._pointenet_shifted = cache
        if not shifted:
            x.add_(b2)
        return x.addmm_(torch.addmm(cache[3], x, w1.T).relu_(), w2.T)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.branch(x)
        return y.add_(x).relu_() if not torch.is_grad_enabled() else (y + x).relu_()


def residual_chain_(blocks: Iterable[ResidualBlock], x: torch.Tensor, shifted: bool = False) -> torch.Tensor:
    """``blocks`` applied in sequence over ``x [M, dim]`` in place (eval, no gradients), each by
    :meth:`ResidualBlock.accumulate_` and its final ReLU; ``shifted``: ``x`` already holds the
    first block's :meth:`~ResidualBlock.outer_bias`. Returns ``x``."""
    for i, block in enumerate(blocks):
        block.accumulate_(x, shifted=shifted and i == 0).relu_()
    return x
