"""Shared pieces of the fused kernels: the in-cache block size, column sums, products, ReLU
gradients, and when a module may work in place."""

from __future__ import annotations

import torch

from ...ops._checks import tracing

# Block sizes of the block-by-block passes, chosen so that a block's temporaries stay in cache.
# The two modes were swept separately (docs/performance.md); each kept the fastest size.

#: Bytes per block of the fused training kernels' passes (:func:`block_rows`,
#: :func:`row_chunks`): 4 MiB.
TRAIN_BLOCK_BYTES = 1 << 22
#: Bytes per intermediate tensor of a chunk of neighbourhoods in eval mode without gradients
#: (the default of :attr:`pointenet.nn.mge.MLGA.chunk_bytes`): 2 MiB.
EVAL_BLOCK_BYTES = 1 << 21


def block_rows(row_bytes: int, block_bytes: int | None = None) -> int:
    """Rows of ``row_bytes`` bytes each that make one in-cache block of ``block_bytes`` bytes
    (default :data:`TRAIN_BLOCK_BYTES`), at least 1."""
    return max(1, (TRAIN_BLOCK_BYTES if block_bytes is None else block_bytes) // row_bytes)


def row_chunks(x: torch.Tensor) -> range:
    """Row offsets of ``x [M, C]`` in blocks of :data:`TRAIN_BLOCK_BYTES` (at least 256 rows), so
    that temporaries stay in cache."""
    return range(0, x.shape[0], max(256, block_rows(x.element_size() * x.shape[1])))


def in_place_eval(training: bool) -> bool:
    """Whether a module may overwrite its own intermediates: eval mode, no gradients, and no
    trace or export (whose graphs must record plain ops, no ``out=`` buffers)."""
    return not (training or torch.is_grad_enabled() or tracing())


def relu_grad(grad: torch.Tensor, x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``grad`` where ``x > 0``, else 0: the backward of ReLU at ``x`` (or at its output), in one
    kernel (a boolean mask times ``grad`` costs a comparison, a dtype copy and a product);
    written into ``out`` if given."""
    if out is None:
        return torch.ops.aten.threshold_backward(grad, x, 0)
    return torch.ops.aten.threshold_backward.grad_input(grad, x, 0, grad_input=out)


def column_sum(x: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over the rows of ``x [M, ...]`` (of ``x * y`` if ``y`` is given): ``[...]``.

    On a CPU with ``T > 1`` threads, as ``T`` sums over consecutive row ranges, then their sum:
    the blocks summed here were just written by an elementwise op that split them across the
    threads the same way, so each thread sums the rows already in its own cache. A plain
    ``sum(0)`` splits the work differently and first moves the block between the cores (3-5x
    slower on a 1 MiB block, docs/performance.md). Both are cascade sums, which keep the
    statistics of rows with ``|mean| >> std`` accurate (unlike BLAS's ``1^T x``)."""
    if y is not None:
        x = x * y
    parts, rows = torch.get_num_threads(), x.shape[0]
    if x.device.type != "cpu" or parts < 2 or rows < 2 * parts or not x.is_contiguous():
        return x.sum(0)
    even = rows - rows % parts
    total = x[:even].view(parts, even // parts, *x.shape[1:]).sum(1).sum(0)
    return total if even == rows else total.add_(x[even:].sum(0))


#: Whether :func:`product` may use oneDNN's fp32 matmul (``torch.ops.mkldnn._linear_pointwise``,
#: the kernel behind PyTorch's own fused CPU linears); False makes it a plain ``mm``.
ONEDNN_PRODUCTS = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def product(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x @ w.T`` for rows ``x [M, in]`` and a weight ``w [out, in]`` (any strides): ``[M, out]``.

    On a CPU, in float32, through oneDNN's matmul where PyTorch has it: on the tall, narrow
    products of whole neighbourhood tensors it runs 1.2-1.8x faster than ``mm`` (MKL)
    (docs/performance.md); results equal to rounding. Not differentiable: for use inside the
    fused training functions."""
    if ONEDNN_PRODUCTS and x.device.type == "cpu" and x.dtype == torch.float32 and not tracing():
        return torch.ops.mkldnn._linear_pointwise(x, w, None, "none", [], "")
    return x @ w.T


def weight_grad(g: torch.Tensor, x: torch.Tensor, groups: int = 8) -> torch.Tensor:
    """``g^T x`` for row gradients ``g [M, out]`` and inputs ``x [M, in]``: the weight gradient
    ``[out, in]`` of ``x @ W^T``.

    On a CPU in float32, as ``groups`` products over consecutive row ranges (one ``bmm``) and
    their sum: for the tall, narrow whole-tensor products of the training functions, 1.05-1.45x
    faster than one ``mm``, whose split of the long inner dimension is costly
    (docs/performance.md). Not differentiable."""
    rows = g.shape[0]
    if g.device.type != "cpu" or g.dtype != torch.float32 or rows % groups or rows < 256 * groups:
        return g.T @ x
    return torch.bmm(g.view(groups, rows // groups, -1).transpose(1, 2), x.view(groups, rows // groups, -1)).sum(0)
