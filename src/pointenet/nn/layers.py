"""Basic channels-last layers: a linear layer with batch norm, and a residual MLP block."""

from __future__ import annotations

import torch
from torch import nn


class LinearBN(nn.Module):
    """Linear -> BatchNorm -> optional ReLU on channels-last tensors.

    The same mathematics as the 1x1 ``Conv1d``/``Conv2d`` + ``BatchNorm`` layers of the authors'
    code: batch-norm statistics are taken over every leading dimension.

    Shapes: ``[..., in_dim] -> [..., out_dim]``.
    """

    def __init__(self, in_dim: int, out_dim: int, bias: bool = False, act: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim, bias=bias)
        self.bn = nn.BatchNorm1d(out_dim)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape[:-1]
        y = self.bn(self.linear(x.reshape(-1, x.shape[-1]))).reshape(*shape, -1)
        return y.relu_() if self.act else y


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
        return (self.outer(self.inner(x)) + x).relu_()
