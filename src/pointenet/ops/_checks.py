"""Input validation shared by the ops: clear ``ValueError``s instead of errors deep inside torch."""

from __future__ import annotations

import torch


def check_points(xyz: torch.Tensor, name: str = "xyz", dims: int = 3, at_least: bool = False) -> None:
    """Raise ``ValueError`` unless ``xyz`` is a floating ``[B, N, dims]`` tensor (``[B, N, dims+]``
    with ``at_least``) of finite values."""
    want = f"[B, N, {dims}{'+' if at_least else ''}]"
    if not isinstance(xyz, torch.Tensor):
        raise ValueError(f"{name} must be a {want} torch.Tensor, got {type(xyz).__name__}")
    if xyz.dim() != 3 or (xyz.shape[-1] < dims if at_least else xyz.shape[-1] != dims):
        raise ValueError(f"{name} must have shape {want}, got {list(xyz.shape)}")
    if not xyz.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {xyz.dtype}")
    if not torch.isfinite(xyz).all():
        bad = int((~torch.isfinite(xyz)).any(-1).sum())
        raise ValueError(f"{name} holds {bad} point(s) with NaN or infinite coordinates")


def tracing() -> bool:
    """Whether the current call is being traced, exported (TorchScript, ONNX) or compiled: such
    graphs must record plain torch ops (no ``out=`` buffers, no calls into other libraries)."""
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling()


def check_count(requested: int, available: int, what: str) -> None:
    """Raise ``ValueError`` when ``requested`` items are asked of ``available`` (or fewer than 1)."""
    if requested < 1:
        raise ValueError(f"{what} must be at least 1, got {requested}")
    if requested > available:
        raise ValueError(f"{what}: requested {requested} but the cloud has only {available} points")


def check_boxes(boxes: torch.Tensor, name: str, dims: tuple[int, ...] = (7,),
                ndim: int | None = None) -> None:
    """Raise ``ValueError`` unless ``boxes`` is a finite floating ``[..., d]`` tensor with ``d`` in
    ``dims`` and non-negative sizes."""
    want = "[" + ("N, " if ndim == 2 else "..., ") + "|".join(map(str, dims)) + "]"
    if not isinstance(boxes, torch.Tensor):
        raise ValueError(f"{name} must be a {want} torch.Tensor, got {type(boxes).__name__}")
    if boxes.dim() < 1 or boxes.shape[-1] not in dims or (ndim is not None and boxes.dim() != ndim):
        raise ValueError(f"{name} must have shape {want}, got {list(boxes.shape)}")
    if not boxes.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {boxes.dtype}")
    if not torch.isfinite(boxes).all():
        raise ValueError(f"{name} holds NaN or infinite values")
    sizes = boxes[..., 3:6] if boxes.shape[-1] == 7 else boxes[..., 2:4]
    if (sizes < 0).any():
        raise ValueError(f"{name} has negative sizes (l, w, h must be >= 0)")
