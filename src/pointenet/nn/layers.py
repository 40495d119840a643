"""Basic channels-last layers: a linear layer with batch norm, and a residual MLP block.

Both compute the same mathematics as the 1x1 ``Conv`` + ``BatchNorm`` (+ ReLU) layers of the
authors' code, in a form that is cheaper on a CPU: in eval mode the batch norm is folded into the
linear layer (one ``addmm``, :func:`folded`); in training mode the batch norm runs as the fused
kernel :func:`~pointenet.nn.fused.batch_norm_rows`.
"""

from __future__ import annotations

from typing import Iterable

import torch
from torch import nn

from .fused import batch_norm_rows
# Aliases of kernel names, importable from here until the next release; their home is
# pointenet.nn.fused (sync_batchnorm's public one: pointenet.nn).
from .fused import (ONEDNN_PRODUCTS, block_rows, bn_train_backward, bn_train_forward, column_sum,  # noqa: F401
                    fused_training, in_place_eval, product, relu_grad, sync_batchnorm, synced, update_running_stats,
                    weight_grad)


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
