"""Multivariate Adaptive Aggregation (MAA, eq. 7) and the concatenation alternative (Tab. 5)."""

from __future__ import annotations

import torch
from torch import nn

from .layers import LinearBN, ResidualBlock

TAILS = ("none", "linear", "residual")


def make_tail(dim: int, tail: str) -> nn.Module:
    """The layer after the aggregation sum: none (eq. 7 as written), a linear + BN + ReLU (released
    ScanObjectNN / ShapeNetPart code) or a residual pair of linears (released ModelNet40 code)."""
    if tail == "none":
        return nn.Identity()
    if tail == "linear":
        return LinearBN(dim, dim)
    if tail == "residual":
        return ResidualBlock(dim, dim, bias=False)
    raise ValueError(f"unknown MAA tail {tail!r}; choose one of {TAILS}")


class BranchWeights(nn.Module):
    """The weighted sum of eq. 7, ``sum_i (alpha^i * f^i + beta^i)``, as a module without submodules.

    Holds one channel-wise weight ``alpha [n_branches, dim]`` (initialised to 1) and bias ``beta
    [n_branches, dim]`` (initialised to 0). Keeping them in a leaf module lets optimizers that
    collect parameters from leaf modules only (OpenPCDet's ``adam_onecycle``) see them.

    Shapes: ``n_branches`` tensors ``[..., dim]`` -> ``[..., dim]``.
    """

    def __init__(self, dim: int, n_branches: int):
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(n_branches, dim))
        self.beta = nn.Parameter(torch.zeros(n_branches, dim))

    def forward(self, branches: list[torch.Tensor]) -> torch.Tensor:
        if len(branches) != self.alpha.shape[0]:
            raise ValueError(f"MAA built for {self.alpha.shape[0]} branches, got {len(branches)}")
        return sum(a * f + b for a, b, f in zip(self.alpha, self.beta, branches))


class MAA(nn.Module):
    """Multivariate Adaptive Aggregation: ``f^g = sum_i (alpha^i * f^i + beta^i)`` (eq. 7).

    One channel-wise weight ``alpha^i`` (initialised to 1) and bias ``beta^i`` (initialised to 0)
    per geometry branch ``i`` (spatial, normal, curvature), then the optional ``tail`` layer.
    ``alpha`` / ``beta`` live in the leaf module ``weights`` (:class:`BranchWeights`, state-dict
    keys ``weights.alpha`` / ``weights.beta``) and read as ``MAA.alpha`` / ``MAA.beta``; state
    dicts with the keys ``alpha`` / ``beta`` directly under the MAA load too.

    Shapes: ``n_branches`` tensors ``[..., dim]`` -> ``[..., dim]``.
    """

    def __init__(self, dim: int, n_branches: int, tail: str = "none"):
        super().__init__()
        self.weights = BranchWeights(dim, n_branches)
        self.tail = make_tail(dim, tail)

    @property
    def alpha(self) -> nn.Parameter:
        """``[n_branches, dim]``: the channel-wise weights ``alpha^i``."""
        return self.weights.alpha

    @property
    def beta(self) -> nn.Parameter:
        """``[n_branches, dim]``: the channel-wise biases ``beta^i``."""
        return self.weights.beta

    def forward(self, branches: list[torch.Tensor]) -> torch.Tensor:
        return self.tail(self.weights(branches))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """Map the keys ``{prefix}alpha`` / ``{prefix}beta`` (MAA holding them itself) to
        ``{prefix}weights.alpha`` / ``{prefix}weights.beta``."""
        for name in ("alpha", "beta"):
            old, new = prefix + name, prefix + "weights." + name
            if old in state_dict and new not in state_dict:
                state_dict[new] = state_dict.pop(old)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class ConcatAggregation(nn.Module):
    """The ablation's alternative to MAA: concatenate the branches, then linear + BN + ReLU.

    Shapes: ``n_branches`` tensors ``[..., dim]`` -> ``[..., dim]``.
    """

    def __init__(self, dim: int, n_branches: int, tail: str = "none"):
        super().__init__()
        self.fuse = LinearBN(dim * n_branches, dim)
        self.tail = make_tail(dim, tail)

    def forward(self, branches: list[torch.Tensor]) -> torch.Tensor:
        return self.tail(self.fuse(torch.cat(branches, -1)))
