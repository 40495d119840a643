"""Farthest point sampling (FPS)."""

from __future__ import annotations

import importlib.util

import numpy as np
import torch

from ._checks import check_count, check_points, tracing

BACKENDS = ("auto", "torch", "numpy", "fpsample")
#: ``auto`` on a CPU takes fpsample (when installed) for clouds of fewer points than this, and
#: the batched numpy loop for larger ones: fpsample's cost grows with the points per pick, the
#: loop's is mostly a fixed few microseconds per pick (measured in docs/performance.md). The
#: choice depends on the cloud's size only, never on the batch: fpsample may break an exact
#: distance tie differently, and a cloud's samples must not depend on its batch-mates.
NUMPY_FROM_POINTS = 8192


def farthest_point_sample(xyz: torch.Tensor, n_samples: int, start_idx: int = 0,
                          backend: str = "auto") -> torch.Tensor:
    """Iteratively pick the point farthest from those already picked.

    The first pick is ``start_idx``; each next pick maximises the squared Euclidean distance to
    the picked set, ties broken by the lowest index (as ``torch.argmax``). Deterministic.

    Args:
        xyz: ``[B, N, 3]`` float coordinates.
        n_samples: number of points to pick, ``1 <= n_samples <= N``.
        start_idx: index of the first pick, in ``[0, N)``.
        backend: ``"torch"`` (batched loop over picks, CPU or CUDA), ``"numpy"`` (the same loop
            in numpy, CPU), ``"fpsample"`` (the optional ``fpsample`` package, CPU;
            ``pip install pointenet[fast]``) or ``"auto"``: on a CPU, fpsample for clouds of
            fewer than :data:`NUMPY_FROM_POINTS` points when installed, else numpy; torch on
            other devices and while tracing or exporting. The torch and numpy loops return
            the same indices; fpsample too, except at exact ties in float32 distance, which it
            does not always break toward the lowest index (seen once in a 16,384-point cloud
            and once in eight 2,048-point clouds of uniform random points; none in sixteen
            1,024-point clouds).

    Returns:
        ``[B, n_samples]`` int64 indices into ``N``.
    """
    check_points(xyz)
    B, N, _ = xyz.shape
    check_count(n_samples, N, "farthest_point_sample n_samples")
    if not 0 <= start_idx < N:
        raise ValueError(f"start_idx must be in [0, {N}), got {start_idx}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown FPS backend {backend!r}; choose one of {BACKENDS}")
    if backend == "auto":
        backend = _auto_backend(xyz)
    if backend == "fpsample":
        return _fps_fpsample(xyz, n_samples, start_idx)
    if backend == "numpy":
        return _fps_numpy(xyz, n_samples, start_idx)
    return _fps_torch(xyz, n_samples, start_idx)


def _auto_backend(xyz: torch.Tensor) -> str:
    """The ``auto`` backend for ``xyz [B, N, 3]`` (see :func:`farthest_point_sample`)."""
    if xyz.device.type != "cpu" or tracing() or xyz.dtype not in (torch.float32, torch.float64):
        return "torch"  # (a traced or exported graph must record the torch ops, not constants)
    if xyz.shape[1] < NUMPY_FROM_POINTS and _has_fpsample():
        return "fpsample"
    return "numpy"


def _has_fpsample() -> bool:
    return importlib.util.find_spec("fpsample") is not None


def _fps_torch(xyz: torch.Tensor, n_samples: int, start_idx: int) -> torch.Tensor:
    """The batched loop over picks, coordinates as ``[3, B, N]`` rows: each step's offsets from
    the last pick broadcast along the contiguous points axis, and the picks are stacked once at
    the end (no write per step). 1.7x faster than over ``[B, N, 3]`` on a CPU, and a graph of
    fewer, cheaper nodes when traced or exported; the same distances, rounded the same way."""
    B = xyz.shape[0]
    coords = xyz.detach().permute(2, 0, 1).contiguous()  # [3, B, N]
    rows = torch.arange(B, device=xyz.device)
    last = torch.full((B,), start_idx, dtype=torch.long, device=xyz.device)
    picks, min_d2 = [last], None
    for _ in range(n_samples - 1):
        gap = coords - coords[:, rows, last].unsqueeze(-1)  # [3, B, N]
        d2 = (gap * gap).sum(0)
        min_d2 = d2 if min_d2 is None else torch.minimum(min_d2, d2)
        last = min_d2.argmax(-1)
        picks.append(last)
    return torch.stack(picks, 1)


def _fps_numpy(xyz: torch.Tensor, n_samples: int, start_idx: int) -> torch.Tensor:
    """:func:`_fps_torch`'s loop in numpy (same arithmetic and rounding, ties to the lowest
    index), writing into preallocated buffers: a few microseconds of overhead per pick instead
    of tens, 2.6-3.5x faster than the torch loop on a CPU, and faster than fpsample once a call
    holds 8,192 points or more (1.6x at 16 x 1024, 2.1x for one 16,384-point cloud)."""
    if xyz.device.type != "cpu" or xyz.dtype not in (torch.float32, torch.float64):
        raise ValueError("the numpy FPS backend takes float32 or float64 CPU tensors; use backend='torch'")
    coords = np.ascontiguousarray(xyz.detach().numpy().transpose(2, 0, 1))  # [3, B, N]
    B, N = coords.shape[1:]
    rows = np.arange(B)
    picks = np.empty((B, n_samples), dtype=np.int64)
    picks[:, 0] = start_idx
    min_d2 = np.full((B, N), np.inf, dtype=coords.dtype)
    gap, d2 = np.empty_like(coords), np.empty_like(min_d2)
    for i in range(1, n_samples):
        np.subtract(coords, coords[:, rows, picks[:, i - 1]][..., None], out=gap)
        np.multiply(gap, gap, out=gap)
        np.add(np.add(gap[0], gap[1], out=d2), gap[2], out=d2)
        np.minimum(min_d2, d2, out=min_d2)
        picks[:, i] = min_d2.argmax(1)
    return torch.from_numpy(picks)


def _fps_fpsample(xyz: torch.Tensor, n_samples: int, start_idx: int) -> torch.Tensor:
    if xyz.device.type != "cpu":
        raise ValueError("the fpsample FPS backend runs on CPU tensors only; use backend='torch'")
    try:
        import fpsample
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("FPS backend 'fpsample' needs: pip install 'pointenet[fast]'") from err
    pts = xyz.detach().to(torch.float32).numpy()
    out = [np.asarray(fpsample.fps_sampling(p, n_samples, start_idx=start_idx), dtype=np.int64)
           for p in pts]
    return torch.from_numpy(np.stack(out))
