"""What every task shares: moving a batch to the model's device."""

from __future__ import annotations

from itertools import chain

import torch
from torch import nn


def model_device(model: nn.Module) -> torch.device:
    """The device of ``model``'s first parameter or buffer (CPU for an empty model)."""
    first = next(chain(model.parameters(), model.buffers()), None)
    return first.device if first is not None else torch.device("cpu")


def to_model_device(model: nn.Module, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``tensors`` on ``model``'s device (no copy when they are there already)."""
    device = model_device(model)
    return tuple(t.to(device, non_blocking=True) for t in tensors)
