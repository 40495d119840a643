"""Farthest point sampling (FPS)."""

from __future__ import annotations

import importlib.util

import numpy as np
import torch

from ._checks import check_count, check_points, tracing

BACKENDS = ("auto", "torch", "fpsample")


def farthest_point_sample(xyz: torch.Tensor, n_samples: int, start_idx: int = 0,
                          backend: str = "auto") -> torch.Tensor:
    """Iteratively pick the point farthest from those already picked.

    The first pick is ``start_idx``; each next pick maximises the squared Euclidean distance to
    the picked set, ties broken by the lowest index (as ``torch.argmax``). Deterministic.

    Args:
        xyz: ``[B, N, 3]`` float coordinates.
        n_samples: number of points to pick, ``1 <= n_samples <= N``.
        start_idx: index of the first pick, in ``[0, N)``.
        backend: ``"torch"`` (batched loop over picks, CPU or CUDA), ``"fpsample"`` (the optional
            ``fpsample`` package, CPU; ``pip install pointenet[fast]``) or ``"auto"`` (fpsample for
            CPU tensors when installed, else torch). The backends return the same indices
            except at exact ties in float32 distance, which ``fpsample`` does not always break
            toward the lowest index (seen once in a 16,384-point cloud and once in eight
            2,048-point clouds of uniform random points; none in sixteen 1,024-point clouds).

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
    if backend == "auto":  # (a traced or exported graph must record the torch ops, not constants)
        backend = "fpsample" if xyz.device.type == "cpu" and _has_fpsample() and not tracing() else "torch"
    if backend == "fpsample":
        return _fps_fpsample(xyz, n_samples, start_idx)
    return _fps_torch(xyz, n_samples, start_idx)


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
