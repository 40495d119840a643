"""k-nearest neighbours, chunked so that the distance matrix never exceeds a bounded block."""

from __future__ import annotations

import torch

from ._checks import check_count, check_points

#: Upper bound on the number of distance-matrix entries held at once (64 Mi floats = 256 MiB).
DEFAULT_BLOCK = 1 << 26


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances.

    Args:
        a: ``[B, M, 3]``; b: ``[B, N, 3]`` float.

    Returns:
        ``[B, M, N]`` float, clamped at 0 (the expansion ``|a|^2 + |b|^2 - 2ab`` can go slightly
        negative in floating point).
    """
    d = torch.baddbmm((a * a).sum(-1, keepdim=True), a, b.transpose(1, 2), alpha=-2.0)
    return (d + (b * b).sum(-1).unsqueeze(1)).clamp_min_(0.0)


def knn(query: torch.Tensor, ref: torch.Tensor, k: int,
        max_block: int = DEFAULT_BLOCK) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` points of ``ref`` nearest to each point of ``query``, nearest first.

    The queries are processed in chunks so that at most ``max_block`` distances are held at once
    (a 16,384 x 16,384 search with batch 1 fits in one 256 MiB block, larger ones are split).

    Args:
        query: ``[B, M, 3]`` float query points.
        ref: ``[B, N, 3]`` float reference points, same batch size, dtype and device.
        k: neighbours per query, ``1 <= k <= N``.
        max_block: maximum number of distance entries computed at once.

    Returns:
        ``(dist2, idx)``: ``[B, M, k]`` squared distances (ascending) and ``[B, M, k]`` int64
        indices into ``N``. Exact ties may come in either order.
    """
    check_points(query, "query")
    check_points(ref, "ref")
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"batch sizes differ: query {query.shape[0]}, ref {ref.shape[0]}")
    B, M, _ = query.shape
    N = ref.shape[1]
    check_count(k, N, "knn k")
    query, ref = query.detach(), ref.detach()
    chunk = max(1, max_block // max(1, B * N))
    dists, idxs = [], []
    for start in range(0, M, chunk):
        d2 = square_distance(query[:, start:start + chunk], ref)
        d, i = d2.topk(k, dim=-1, largest=False, sorted=True)
        dists.append(d)
        idxs.append(i)
    if len(dists) == 1:
        return dists[0], idxs[0]
    return torch.cat(dists, 1), torch.cat(idxs, 1)
