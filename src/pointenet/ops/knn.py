"""k-nearest neighbours, chunked so that the distance matrix never exceeds a bounded block."""

from __future__ import annotations

import math

import torch

from ._checks import check_count, check_points, tracing

#: Upper bound on the number of distance-matrix entries held at once (64 Mi floats = 256 MiB).
DEFAULT_BLOCK = 1 << 26
#: Distance entries per block in the usual case: about 2 MiB of float32, so that the distances are
#: written and selected from in cache rather than from main memory.
CACHE_BLOCK = 1 << 19


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances.

    Args:
        a: ``[B, M, 3]``; b: ``[B, N, 3]`` float.

    Returns:
        ``[B, M, N]`` float, clamped at 0 (the expansion ``|a|^2 + |b|^2 - 2ab`` can go slightly
        negative in floating point).

    The terms are rounded in the order of the authors' code (``-2ab``, then ``+ |a|^2``, then
    ``+ |b|^2``), not fused into one ``baddbmm``: a near-tie at the ``k``-th neighbour then breaks
    the same way as there (with the fused rounding, about one neighbourhood in 8,000 of a
    ShapeNetPart batch picked the other point, moving that centre's features by up to 6 %).
    """
    d = torch.bmm(a, b.transpose(1, 2)).mul_(-2.0)
    return d.add_((a * a).sum(-1, keepdim=True)).add_((b * b).sum(-1).unsqueeze(1)).clamp_min_(0.0)


def group_size(n: int, k: int) -> int:
    """Columns per group for :func:`smallest` on rows of ``n`` entries (1: no pruning). Grouping
    pays when the groups' minima and the ``k`` groups' members are both far fewer than ``n``, and
    only where ``topk`` runs an ``nth_element`` over the whole row (``64 k > n``; below that it
    keeps a heap of ``k``, which is already cheap)."""
    return round(0.8 * math.sqrt(n / k)) if 12 * k <= n < 64 * k else 1


def break_ties(d: torch.Tensor, values: torch.Tensor, cols: torch.Tensor,
               k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` smallest entries of each row of ``d [..., N]``, canonical: exact ties go to the
    lower column, both across the ``k``-th place and in the order within the selection.

    ``values`` (ascending) and ``cols`` are the ``k + 1`` smallest (or all ``N`` when ``k = N``) as
    any selection (``topk``) gives them, ties in any order; the extra one tells whether a tie
    crosses the ``k``-th place. ``topk`` leaves ties unspecified, and which of two equidistant
    points is a neighbour (or which comes first, e.g. inside the surface neighbours) changes a
    model's output. Rows with ties are rare (float32 distances of distinct points, or duplicated
    points) and fixed alone. Returns ``(values, cols)``, ``[..., k]``. (Traced or exported graphs
    keep ``topk``'s order: the fix is data-dependent control flow.)
    """
    if tracing():
        return values[..., :k], cols[..., :k]
    if values.shape[-1] > k:
        over = values[..., k] == values[..., k - 1]
        values, cols = values[..., :k].clone(), cols[..., :k].clone()
        if over.any():
            rows = over.nonzero(as_tuple=True)
            v, c = torch.sort(d[rows], dim=-1, stable=True)
            values[rows], cols[rows] = v[..., :k], c[..., :k]
    tied = (values[..., 1:] == values[..., :-1]).any(-1)
    if tied.any():
        rows = tied.nonzero(as_tuple=True)
        c, perm = cols[rows].sort(-1)
        v, order = values[rows].gather(-1, perm).sort(dim=-1, stable=True)
        values[rows], cols[rows] = v, c.gather(-1, order)
    return values, cols


def smallest(d: torch.Tensor, k: int, groups: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` smallest entries of each row of ``d [..., N]``, ascending (ties by column, see
    :func:`break_ties`), and their columns.

    Exact, with fewer comparisons than ``topk`` over whole rows: the columns are split into ``S``
    interleaved groups of ``L`` (column ``j`` in group ``j mod S``). Each of the ``k`` smallest
    entries lies in a group whose minimum is at most the ``k``-th smallest value, and at most ``k``
    groups have such a minimum, so the ``k`` groups with the smallest minima hold the answer
    (with ties at the ``k``-th value, an equally near set, made canonical by :func:`break_ties`).
    ``topk`` then runs over ``S`` minima and ``k L`` candidates instead of ``N`` entries.
    ``groups`` = ``L`` (default :func:`group_size`).

    Returns ``(values, columns)``, both ``[..., k]``.
    """
    N = d.shape[-1]
    kk = min(k + 1, N)  # one more, for ties at the k-th place
    L = group_size(N, kk) if groups is None else groups
    S = N // L
    if L <= 1 or S < kk:
        return break_ties(d, *d.topk(kk, -1, largest=False, sorted=True), k)
    minima = d[..., :S]
    for i in range(1, L):
        minima = torch.minimum(minima, d[..., i * S:(i + 1) * S])
    near = minima.topk(kk, -1, largest=False, sorted=False)[1]                   # [..., kk] groups
    members = torch.arange(0, L * S, S, device=d.device)
    cols = (near.unsqueeze(-1) + members).flatten(-2)                            # [..., kk L]
    if L * S < N:  # the last N - L S columns are in no group: always candidates
        rest = torch.arange(L * S, N, device=d.device).expand(*cols.shape[:-1], -1)
        cols = torch.cat([cols, rest], -1)
    values, pick = d.gather(-1, cols).topk(kk, -1, largest=False, sorted=True)
    return break_ties(d, values, cols.gather(-1, pick), k)


def knn(query: torch.Tensor, ref: torch.Tensor, k: int,
        max_block: int = DEFAULT_BLOCK) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` points of ``ref`` nearest to each point of ``query``, nearest first.

    The queries are processed in blocks of about :data:`CACHE_BLOCK` distances (at least one query
    per cloud, and never more than ``max_block`` distances at once), each selected by
    :func:`smallest`. Traced or exported graphs take all queries in one block, so that they hold
    for every batch size.

    Args:
        query: ``[B, M, 3]`` float query points.
        ref: ``[B, N, 3]`` float reference points, same batch size, dtype and device.
        k: neighbours per query, ``1 <= k <= N``.
        max_block: maximum number of distance entries computed at once.

    Returns:
        ``(dist2, idx)``: ``[B, M, k]`` squared distances (ascending) and ``[B, M, k]`` int64
        indices into ``N``. Exact ties go to the lower index (:func:`break_ties`), so the result
        does not depend on how the selection was computed.
    """
    check_points(query, "query")
    check_points(ref, "ref")
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"batch sizes differ: query {query.shape[0]}, ref {ref.shape[0]}")
    B, M, _ = query.shape
    N = ref.shape[1]
    check_count(k, N, "knn k")
    query, ref = query.detach(), ref.detach()
    # traced: one block (a traced loop would keep the recorded batch's block starts while its
    # block size, computed from B, followed the run's batch, and the blocks would overlap)
    queries_per_block = M if tracing() else max(1, min(max_block, max(CACHE_BLOCK, B * N)) // max(1, B * N))
    dists, idxs = [], []
    for start in range(0, M, queries_per_block):
        d, i = smallest(square_distance(query[:, start:start + queries_per_block], ref), k)
        dists.append(d)
        idxs.append(i)
    if len(dists) == 1:
        return dists[0], idxs[0]
    return torch.cat(dists, 1), torch.cat(idxs, 1)
