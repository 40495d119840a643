"""The MLP building blocks of the detector (channels-last, linear + batch norm + ReLU)."""

from __future__ import annotations

from torch import nn

from ...nn.layers import LinearBN


def shared_mlp(dims) -> nn.Sequential:
    """Shared MLP ``dims[0] -> ... -> dims[-1]`` of linear + BN + ReLU layers (channels-last)."""
    return nn.Sequential(*[LinearBN(a, b) for a, b in zip(dims[:-1], dims[1:])])


def mlp_head(in_dim: int, hidden, out_dim: int) -> nn.Sequential:
    """``in_dim -> hidden... (linear + BN + ReLU) -> out_dim`` (plain linear)."""
    dims = [in_dim, *hidden]
    return nn.Sequential(*[LinearBN(a, b) for a, b in zip(dims[:-1], dims[1:])], nn.Linear(dims[-1], out_dim))
