"""The MLP building blocks of the detector (channels-last, linear + batch norm + ReLU, or linear +
ReLU without normalisation)."""

from __future__ import annotations

import math

from torch import nn

from ...nn.layers import LinearBN

#: Normalisations of the MLP layers: ``bn`` (batch norm over every leading dimension) or ``none``.
NORMS = ("bn", "none")


def _check_norm(norm: str) -> None:
    if norm not in NORMS:
        raise ValueError(f"unknown norm {norm!r}; choose one of {NORMS}")


def linear_act(in_dim: int, out_dim: int, norm: str = "bn") -> nn.Module:
    """One channels-last layer ``in_dim -> out_dim``: linear + BN + ReLU (``bn``) or linear (with
    bias) + ReLU (``none``, each row computed on its own)."""
    _check_norm(norm)
    if norm == "bn":
        return LinearBN(in_dim, out_dim)
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.ReLU())


def shared_mlp(dims, norm: str = "bn") -> nn.Sequential:
    """Shared MLP ``dims[0] -> ... -> dims[-1]`` of :func:`linear_act` layers (channels-last)."""
    return nn.Sequential(*[linear_act(a, b, norm) for a, b in zip(dims[:-1], dims[1:])])


def mlp_head(in_dim: int, hidden, out_dim: int, norm: str = "bn") -> nn.Sequential:
    """``in_dim -> hidden... (`` :func:`linear_act` ``) -> out_dim`` (plain linear)."""
    dims = [in_dim, *hidden]
    return nn.Sequential(*[linear_act(a, b, norm) for a, b in zip(dims[:-1], dims[1:])],
                         nn.Linear(dims[-1], out_dim))


def class_head(in_dim: int, hidden, num_classes: int, norm: str = "bn") -> nn.Sequential:
    """:func:`mlp_head` to ``num_classes`` sigmoid logits whose last bias starts at the focal-loss
    prior: every class scores 0.01 at initialisation (``bias = -log 99``)."""
    head = mlp_head(in_dim, hidden, num_classes, norm)
    nn.init.constant_(head[-1].bias, -math.log(99.0))
    return head
