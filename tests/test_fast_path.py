"""The fast models against the literal reference (same weights, perturbed away from their initial
values; eval and train mode, every gradient, float32 and float64), the fused batch norm against
autograd, chunked evaluation, and folded batch norm caching."""

import copy

import pytest
import torch

from pointenet.benchmarks.reference import perturb_, reference_from, tensor_pairs
from pointenet.benchmarks.runner import sample_inputs
from pointenet.models import create_model
from pointenet.nn import fused as kernels
from pointenet.nn import layers
from pointenet.nn.fused import batchnorm, blocks, mlga
from pointenet.nn.mge import MLGA


def _calibrated(**kw):
    """A small classifier with running statistics from a train-mode pass, then every parameter
    and statistic perturbed (:func:`perturb_`: MAA's alpha != 1, beta != 0, batch norm's affine
    away from 1, 0)."""
    torch.manual_seed(0)
    model = create_model("pointenet-cls", num_classes=7, num_points=256, embed_dim=12, k=10,
                         surface_neighbours=(10, 6, None, None), head_dims=(32, 16), **kw)
    with torch.no_grad():
        model(torch.rand(4, 256, 3))  # non-trivial running statistics
    return perturb_(model, seed=0)


def _swap_surface_branches_(model):
    """MAA's alpha / beta of the normal and curvature branches exchanged in every stage: a model
    that pairs them with the wrong branches."""
    with torch.no_grad():
        for stage in model.encoder.stages:
            if stage.surface:
                for p in (stage.aggregate.alpha, stage.aggregate.beta):
                    p.copy_(p[[0, 2, 1]])


def test_perturbation_moves_every_parameter_and_statistic():
    """After :func:`perturb_`, no parameter or running statistic keeps its initial value, and MAA's
    alpha / beta differ between the branches (eq. 7 is no plain sum)."""
    torch.manual_seed(0)
    model = create_model("pointenet-cls", num_classes=7, num_points=256, embed_dim=12, k=10,
                         surface_neighbours=(10, 6, None, None), head_dims=(32, 16), maa_tail="residual")
    before = {n: t.clone() for n, t in model.state_dict().items()}
    perturb_(model, seed=0)
    for n, t in model.state_dict().items():
        if not n.endswith("num_batches_tracked"):
            assert (t != before[n]).all(), n
    for stage in model.encoder.stages[:2]:
        for p in (stage.aggregate.alpha, stage.aggregate.beta):
            assert (p[0] - p[1]).abs().min() > 0 and (p[1] - p[2]).abs().min() > 0
    again = create_model("pointenet-cls", num_classes=7, num_points=256, embed_dim=12, k=10,
                         surface_neighbours=(10, 6, None, None), head_dims=(32, 16), maa_tail="residual")
    again.load_state_dict(before)
    perturb_(again, seed=0)  # seeded: the same values again
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))


@pytest.mark.parametrize("tail", ["residual", "linear", "none"])
def test_fast_equals_literal_reference_eval(tail):
    fast = _calibrated(maa_tail=tail, keep_unused=True).eval()
    ref = reference_from(fast).eval()
    x = torch.rand(3, 256, 3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = fast(x), ref(x)
    assert ((a - b).abs().max() / b.abs().max()) <= 1e-4
    _swap_surface_branches_(fast)  # the comparison can fail: alpha / beta on the wrong branches
    with torch.no_grad():
        assert ((fast(x) - b).abs().max() / b.abs().max()) > 1e-3


def test_chunked_eval_equals_unchunked(monkeypatch):
    fast = _calibrated().eval()
    x = torch.rand(2, 256, 3)
    with torch.no_grad():
        monkeypatch.setattr(MLGA, "chunk_bytes", 1 << 40)
        whole = fast(x)
        monkeypatch.setattr(MLGA, "chunk_bytes", 4096)  # one group per chunk
        assert torch.allclose(fast(x), whole, atol=1e-6)


@pytest.mark.parametrize("relu", [False, True])
def test_fused_batch_norm_matches_autograd_over_many_chunks(monkeypatch, relu):
    monkeypatch.setattr(blocks, "TRAIN_BLOCK_BYTES", 1024)  # 256-row blocks
    torch.manual_seed(0)
    x = torch.randn(1000, 6, dtype=torch.double, requires_grad=True)
    w = torch.rand(6, dtype=torch.double, requires_grad=True)
    b = torch.randn(6, dtype=torch.double, requires_grad=True)
    fused = lambda x, w, b: kernels.TrainBatchNormAct.apply(x, w, b, 1e-5, relu, False)[0]  # noqa: E731
    ref = torch.nn.functional.batch_norm(x, None, None, w, b, training=True, eps=1e-5)
    ref = torch.relu(ref) if relu else ref
    up = torch.randn(ref.shape, dtype=torch.double)   # every gradient element against autograd's
    for a, r in zip(torch.autograd.grad(fused(x, w, b), (x, w, b), up), torch.autograd.grad(ref, (x, w, b), up)):
        assert torch.allclose(a, r, atol=1e-10)
    assert torch.autograd.gradcheck(fused, (x, w, b), fast_mode=True)
    bn, bn_ref = torch.nn.BatchNorm1d(6).double(), torch.nn.BatchNorm1d(6).double()
    y = kernels.batch_norm_rows(x, bn, relu=relu)
    y_ref = bn_ref(x)
    y_ref = torch.relu(y_ref) if relu else y_ref
    assert torch.allclose(y, y_ref, atol=1e-10)
    assert torch.allclose(bn.running_var, bn_ref.running_var) and torch.allclose(bn.running_mean, bn_ref.running_mean)


def test_folded_cache_follows_weight_updates():
    fast = _calibrated().eval()
    x = torch.rand(2, 256, 3)
    with torch.no_grad():
        before = fast(x)
        fast.head[0].linear.weight.mul_(2.0)  # an in-place update bumps the version counter
        after = fast(x)
    assert not torch.allclose(before, after)
    ref = reference_from(fast).eval()
    with torch.no_grad():
        assert torch.allclose(after, ref(x), rtol=1e-4, atol=1e-5)


def test_folded_weights_follow_running_statistics_updated_without_grad():
    """Eval after a no-grad train-mode pass (re-estimating BN statistics) uses the new statistics."""
    torch.manual_seed(0)
    layer = layers.LinearBN(4, 3)
    x = torch.randn(64, 4) * 2 + 1
    with torch.no_grad():
        before = layer.eval()(x)
        layer.train()(x)
        after = layer.eval()(x)
        want = torch.relu(layer.bn(layer.linear(x)))
    assert not torch.allclose(before, after)
    assert torch.allclose(after, want, atol=1e-6)


def _literal_linear_bn(layer, x, relu):
    """Eval-mode ``LinearBN`` written out in float64: ``relu?(gamma (W x + b - mu) / sqrt(var +
    eps) + beta)``, the batch norm's own formula, not a fold."""
    lin, bn = layer.linear, layer.bn
    h = x.double() @ lin.weight.double().T + (0 if lin.bias is None else lin.bias.double())
    y = (h - bn.running_mean.double()) / torch.sqrt(bn.running_var.double() + bn.eps) * bn.weight.double() \
        + bn.bias.double()
    return y.relu() if relu else y


@pytest.mark.parametrize("bias,act", [(True, True), (False, False)])
def test_folded_linear_bn_equals_batch_norm_at_random_affine(bias, act):
    """Eval-mode ``LinearBN`` (batch norm folded into the linear, cached) at random ``gamma``,
    ``beta``, running statistics and weights, against the batch norm's formula in float64: a fold
    that drops the learned affine (or the running mean, or the linear's bias) fails."""
    torch.manual_seed(0)
    layer = perturb_(layers.LinearBN(6, 5, bias=bias, act=act), seed=3).eval()
    x = torch.randn(40, 6, generator=torch.Generator().manual_seed(4)) * 2
    want = _literal_linear_bn(layer, x, act)
    with torch.no_grad():
        for _ in range(2):  # the second call takes the cached fold
            assert torch.allclose(layer(x).double(), want, rtol=1e-5, atol=1e-5)
    assert (layer.bn.weight - 1).abs().min() > 0.01 and layer.bn.bias.abs().min() > 0.001


def test_batch_statistics_do_not_cancel_when_the_mean_dwarfs_the_spread(monkeypatch):
    """float32 rows around 1000 with std 0.01: the block-merged variance keeps its digits (the
    one-pass ``E[x^2] - E[x]^2`` in float32 would give noise of order 1e-1)."""
    monkeypatch.setattr(blocks, "TRAIN_BLOCK_BYTES", 1024)
    x = torch.randn(5000, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.01 + 1000
    chunks = kernels.row_chunks(x.float())
    total, sumsq, n = kernels.block_stats(x.float()[s:s + chunks.step] for s in chunks)
    assert n == 5000
    assert torch.allclose((sumsq / n).double(), x.var(0, unbiased=False), rtol=1e-3)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_column_sum_equals_float64_sum(threads):
    """Sums by row ranges (one per thread) with a remainder, too few rows, a product, a strided
    view: all equal to the float64 sum."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(1)
        x, y = (torch.randn(1001, 7, generator=g) * 0.01 + 1000 for _ in range(2))
        for a, b in ((x, None), (x[:1000], None), (x[:4], None), (x[:1], None), (x, y), (x[:, ::2], None)):
            want = (a.double() * (1 if b is None else b.double())).sum(0)
            assert torch.allclose(kernels.column_sum(a, b).double(), want, rtol=1e-6, atol=0)
    finally:
        torch.set_num_threads(before)


def _pool_chunks(monkeypatch, centres, K, D, itemsize=8):
    monkeypatch.setattr(blocks, "TRAIN_BLOCK_BYTES", centres * K * D * itemsize)


def test_residual_relu_pool_matches_autograd_composition(monkeypatch):
    from pointenet.nn.mge import max_mean_pool, residual_max_mean_pool
    _pool_chunks(monkeypatch, 3, 9, 5)
    g = torch.Generator().manual_seed(0)
    y, x = (torch.randn(2, 20, 9, 5, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(2))
    out = residual_max_mean_pool(y, x)
    ref = max_mean_pool((y + x).relu())
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    assert torch.allclose(out, ref, atol=1e-12)
    for a, b in zip(torch.autograd.grad(out, (y, x), grad), torch.autograd.grad(ref, (y, x), grad)):
        assert torch.allclose(a, b, atol=1e-12)
    assert torch.autograd.gradcheck(residual_max_mean_pool, (y, x), fast_mode=True)


@pytest.mark.parametrize("paired", [True, False])
@pytest.mark.parametrize("weighted", [True, False])
def test_fused_spatial_encoding_matches_autograd_composition(monkeypatch, weighted, paired):
    """Eq. 4 in training mode (gather, centre sum, batch norm, ReLU, PosE weighting) against the
    same steps by autograd: output, gradients of the projections and BN parameters, running stats;
    with the statistics from neighbour sums and the one-sweep backward (``paired``) and with the
    formed pairs' statistics and the two-sweep backward."""
    from pointenet.nn.fused import SpatialEncodingTrain, encode_train, flat_rows
    from pointenet.ops import gather
    B, N, G, K, D = 2, 50, 13, 7, 6
    _pool_chunks(monkeypatch, 3, K, D)
    g = torch.Generator().manual_seed(0)
    proj = torch.randn(B, N, D, generator=g, dtype=torch.float64, requires_grad=True)
    ctr = torch.randn(B, G, D, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, N, (B, G, K), generator=g)
    w = torch.rand(B, G, K, D, generator=g, dtype=torch.float64) if weighted else None
    bn, bn_ref = torch.nn.BatchNorm1d(D).double(), torch.nn.BatchNorm1d(D).double()
    with torch.no_grad():
        bn.weight.uniform_(0.5, 2.0)
        bn.bias.uniform_(-1.0, 1.0)
    bn_ref.load_state_dict(bn.state_dict())
    rows = flat_rows(idx, N)
    flat_w = None if w is None else w.reshape(-1, K, D)
    if paired:
        assert mlga.pair_stats(proj.reshape(-1, D), ctr.reshape(-1, D), rows) is not None
    else:
        monkeypatch.setattr(mlga, "pair_stats", lambda *args, **kw: None)
    out = encode_train(proj.reshape(-1, D), ctr.reshape(-1, D), rows, flat_w, bn).view(B, G, K, D)
    u = gather(proj, idx) + ctr.unsqueeze(-2)
    ref = bn_ref(u.reshape(-1, D)).reshape(u.shape).relu()
    ref = (ref + w) * w if weighted else ref
    grad = torch.randn(out.shape, generator=g, dtype=torch.float64)
    assert torch.allclose(out, ref, atol=1e-12)
    got = torch.autograd.grad(out, (proj, ctr, bn.weight, bn.bias), grad)
    want = torch.autograd.grad(ref, (proj, ctr, bn_ref.weight, bn_ref.bias), grad)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, atol=1e-10)
    assert torch.allclose(bn.running_mean, bn_ref.running_mean) and torch.allclose(bn.running_var, bn_ref.running_var)
    assert torch.autograd.gradcheck(
        lambda p, c: SpatialEncodingTrain.apply(p.reshape(-1, D), c.reshape(-1, D), rows, flat_w,
                                                 bn.weight, bn.bias, 1e-5, False)[0], (proj, ctr),
        fast_mode=True)


def _pairs(g, cancel):
    """Projections of 2 x 40 points and 2 x 9 centres with 5 neighbours each (flat rows). With
    ``cancel`` the points come in groups of 5 with projections equal up to 1e-3, each centre's
    neighbours are one group, and its projection is minus the group's: ``u`` of order 1e-3."""
    from pointenet.nn.fused import flat_rows
    idx = torch.randint(0, 40, (2, 9, 5), generator=g)
    proj = torch.randn(80, 4, generator=g) * 3 + 5
    ctr = torch.randn(18, 4, generator=g) - 2
    if cancel:
        idx = (torch.arange(9).view(1, 9, 1) % 8 * 5 + torch.arange(5)).expand(2, 9, 5)
        proj = proj[:16].repeat_interleave(5, 0) + 1e-3 * torch.randn(80, 4, generator=g)
    rows = flat_rows(idx, 40)
    if cancel:
        ctr = -proj[rows[:, 0]] + 1e-3 * torch.randn(18, 4, generator=g)
    return proj, ctr, rows


def test_pair_statistics_equal_those_of_the_formed_pairs():
    """Eq. 4's batch statistics from per-centre neighbour sums (float32) against the pairs formed in
    float64; where the sum cancels (the projections nearly ``f_j - f_c``) the shortcut declines and
    the fused function takes the formed pairs' statistics instead."""
    from pointenet.nn.fused import encode_train, pair_stats
    g = torch.Generator().manual_seed(0)
    for cancel in (False, True):
        proj, ctr, rows = _pairs(g, cancel)
        u = (proj.double()[rows] + ctr.double().unsqueeze(1)).reshape(-1, 4)
        var = u.var(0, unbiased=False)
        stats = pair_stats(proj, ctr, rows)
        if cancel:
            assert stats is None
        else:
            total, sumsq, n = stats
            assert n == 90
            assert torch.allclose(total.double(), u.sum(0), rtol=1e-6)
            assert torch.allclose(sumsq.double() / n, var, rtol=1e-5)
        bn = torch.nn.BatchNorm1d(4, momentum=1.0)
        encode_train(proj.requires_grad_(), ctr.requires_grad_(), rows, None, bn)
        assert torch.allclose(bn.running_mean.double(), u.mean(0), rtol=1e-5, atol=1e-6)
        assert torch.allclose(bn.running_var.double(), var * 90 / 89, rtol=1e-3 if cancel else 1e-5)


@pytest.mark.parametrize("shifted", [False, True])
def test_residual_accumulate_in_place_equals_block(shifted):
    """``accumulate_`` (bias moved into the input, outer product accumulated in place) against
    the block's own composition ``branch(x) + x`` in float64."""
    torch.manual_seed(0)
    block = layers.ResidualBlock(12, 6).double()
    with torch.no_grad():
        block(torch.randn(64, 12, dtype=torch.float64) * 3 + 1)  # non-trivial running statistics
    perturb_(block, seed=1).eval()
    x = torch.randn(50, 12, dtype=torch.float64)
    with torch.no_grad():
        want = _literal_linear_bn(block.outer, _literal_linear_bn(block.inner, x, True), False) + x
        buf = x + block.outer_bias() if shifted else x.clone()
        got = block.accumulate_(buf, shifted=shifted)
    assert got.data_ptr() == buf.data_ptr()
    assert torch.allclose(got, want, rtol=0, atol=1e-12)


def test_residual_pool_train_matches_autograd_composition(monkeypatch):
    """The fused last residual block + pooling (training mode) against autograd through the
    block and ``max_mean_pool``, float64: output, input and parameter gradients, running stats."""
    from pointenet.nn.fused import residual_pool_train
    from pointenet.nn.mge import max_mean_pool

    monkeypatch.setattr(blocks, "TRAIN_BLOCK_BYTES", 2048)  # many blocks in every sweep
    torch.manual_seed(3)
    fused = layers.ResidualBlock(8, 4).double().train()
    plain = layers.ResidualBlock(8, 4).double().train()
    plain.load_state_dict(fused.state_dict())
    x = (torch.randn(30, 5, 8, dtype=torch.float64) * 2 + 0.5).requires_grad_()
    x2 = x.detach().clone().requires_grad_()
    up = torch.randn(30, 8, dtype=torch.float64)
    a = residual_pool_train(fused, x)
    monkeypatch.setattr(batchnorm, "fused_training", lambda bn, rows: False)  # plain nn.BatchNorm1d
    y = plain.branch(x2.reshape(-1, 8)).reshape(30, 5, 8)
    b = max_mean_pool((y + x2).relu())
    assert torch.allclose(a, b, rtol=0, atol=1e-12)
    (a * up).sum().backward()
    (b * up).sum().backward()
    assert torch.allclose(x.grad, x2.grad, rtol=0, atol=1e-10)
    for (name, p), q in zip(fused.named_parameters(), plain.parameters()):
        assert torch.allclose(p.grad, q.grad, rtol=0, atol=1e-10), name
    for p, q in zip(fused.buffers(), plain.buffers()):
        assert torch.allclose(p.double(), q.double(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("onednn", [True, False])
def test_product_equals_float64_matmul(monkeypatch, onednn):
    """``kernels.product`` (oneDNN's fp32 matmul where available, else ``mm``) against the float64
    product, for a contiguous and a transposed weight, as the fused training functions call it."""
    monkeypatch.setattr(blocks, "ONEDNN_PRODUCTS", onednn and blocks.ONEDNN_PRODUCTS)
    g = torch.Generator().manual_seed(5)
    x, w = torch.randn(3001, 72, generator=g), torch.randn(36, 72, generator=g)
    for weight in (w, w.T.contiguous().T):
        exact = x.double() @ weight.double().T
        got = kernels.product(x, weight)
        assert got.shape == (3001, 36) and got.dtype == torch.float32
        assert float((got - exact).abs().max() / exact.abs().max()) < 1e-5
    wide = torch.randn(72, 36, generator=g)  # the backward's dh1 = dh2 @ w2 as product(dh2, w2.T)
    assert torch.allclose(kernels.product(x, wide.T), (x.double() @ wide.double()).float(), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("rows", [4096, 4095, 64])
def test_weight_grad_equals_float64_product(rows):
    """``kernels.weight_grad`` (grouped ``bmm`` where the rows split evenly, else ``mm``) against
    the float64 ``g^T x``, in both of the shapes the residual-pool backward asks for."""
    gen = torch.Generator().manual_seed(6)
    for out_dim, in_dim in ((36, 72), (72, 36)):
        g, x = torch.randn(rows, out_dim, generator=gen), torch.randn(rows, in_dim, generator=gen)
        exact = g.double().T @ x.double()
        got = kernels.weight_grad(g, x)
        assert got.shape == (out_dim, in_dim) and got.dtype == torch.float32
        assert float((got - exact).abs().max() / exact.abs().max()) < 1e-5


def _calibrated_partseg():
    torch.manual_seed(0)
    model = create_model("pointenet-partseg", num_parts=9, num_categories=3, num_points=256, embed_dim=12, k=10,
                         reducers=(2, 2, 2, 2), surface_neighbours=(10, 6, None, None),
                         decoder_dims=(48, 32, 24, 16), decoder_blocks=(2, 1, 1, 1), global_dim=8,
                         category_dim=8, head_dim=16, maa_tail="linear")
    with torch.no_grad():
        model(torch.rand(4, 256, 6), torch.tensor([0, 1, 2, 1]))  # non-trivial running statistics
    return perturb_(model, seed=0)


def test_fast_partseg_equals_literal_reference_eval():
    fast = _calibrated_partseg().eval()
    ref = reference_from(fast).eval()
    g = torch.Generator().manual_seed(4)
    x = torch.cat([torch.rand(3, 256, 3, generator=g), torch.nn.functional.normalize(torch.randn(3, 256, 3, generator=g), dim=-1)], -1)
    cat = torch.tensor([2, 0, 1])
    with torch.no_grad():
        a, b = fast(x, cat), ref(x, cat)
    assert a.shape == b.shape == (3, 256, 9)
    assert ((a - b).abs().max() / b.abs().max()) <= 1e-4
    with torch.no_grad():  # the comparison can fail: another category gives other logits
        assert ((fast(x, torch.tensor([0, 0, 1])) - b).abs().max() / b.abs().max()) > 1e-3


@pytest.mark.parametrize("preset", ["synthetic", "synthetic-parts"])
def test_bench_compares_fast_and_reference_outputs(preset):
    """``pointenet bench``'s runner on a classification and a part-segmentation preset: equal
    outputs (the figure the issue bounds by 1e-4) and every timing reported (not asserted on)."""
    from pointenet.benchmarks.runner import compare

    res = compare(preset, batch=2, repeat=1)
    assert res["max_rel_diff"] <= 1e-4
    assert res["allocator"] in ("tuned", "default") and res["cpu"].endswith(")")
    for key in ("speedup_infer", "speedup_infer_b1", "speedup_train", "fast_train_step_ms", "ref_latency_b2_ms"):
        assert res[key] > 0


def test_residual_pool_train_shares_the_gradient_of_tied_maxima(monkeypatch):
    """Duplicated neighbours (identical rows, so every channel's maximum is tied): the fused
    function's gradients equal autograd through ``amax``, which shares a tied maximum's gradient."""
    from pointenet.nn.fused import residual_pool_train

    torch.manual_seed(4)
    fused = layers.ResidualBlock(6, 3).double().train()
    plain = layers.ResidualBlock(6, 3).double().train()
    plain.load_state_dict(fused.state_dict())
    base = torch.randn(10, 4, 6, dtype=torch.float64)
    x = torch.cat([base, base[:, :2]], 1).requires_grad_()  # neighbours 4, 5 repeat 0, 1
    x2 = x.detach().clone().requires_grad_()
    up = torch.randn(10, 6, dtype=torch.float64)
    (residual_pool_train(fused, x) * up).sum().backward()
    monkeypatch.setattr(batchnorm, "fused_training", lambda bn, rows: False)
    z = (plain.branch(x2.reshape(-1, 6)).reshape(10, 6, 6) + x2).relu()
    ((z.amax(1) + z.mean(1)) * up).sum().backward()
    assert torch.allclose(x.grad, x2.grad, rtol=0, atol=1e-10)
    for p, q in zip(fused.parameters(), plain.parameters()):
        assert torch.allclose(p.grad, q.grad, rtol=0, atol=1e-10)


#: Small models of each preset family: ModelNet40's (residual MAA tail, xyz), ScanObjectNN's
#: (two blocks in stage 1, surface branches in three stages, xyz + height, linear tail) and
#: ShapeNetPart's (part segmenter: decoder, global context, category token; xyz + normals).
FAMILIES = {
    "modelnet40": ("pointenet-cls", dict(num_classes=7, embed_dim=12, k=10, surface_neighbours=(10, 6, None, None),
                                         head_dims=(32, 16), maa_tail="residual")),
    "scanobjectnn": ("pointenet-cls", dict(num_classes=5, input_features=("xyz", "height"), embed_dim=12, k=10,
                                           blocks=(2, 1, 1, 1), surface_neighbours=(10, 8, 4, None),
                                           head_dims=(32, 16), maa_tail="linear")),
    "shapenetpart": ("pointenet-partseg", dict(num_parts=9, num_categories=3, embed_dim=12, k=10,
                                               reducers=(2, 2, 2, 2), surface_neighbours=(10, 6, None, None),
                                               decoder_dims=(48, 32, 24, 16),
                                               decoder_blocks=(2, 1, 1, 1), global_dim=8, category_dim=8, head_dim=16,
                                               maa_tail="linear")),
}
#: Relative error bounds of the training-mode comparison, 5-8x the errors measured with these
#: models and inputs. float64: the fast model against the reference, both in float64, output and
#: every gradient (measured at most 6.3e-12). float32: the fast model in float32 against the
#: float64 reference, ``(output, worst gradient)`` per family (measured 4.2e-6, 3.2e-4;
#: 4.5e-5, 1.7e-4; 2.4e-5, 2.2e-3; the reference itself in float32 errs by 1.8e-5, 1.0e-3;
#: 4.0e-5, 2.1e-3; 3.2e-5, 3.1e-2).
F64_BOUND = 5e-11
F32_BOUNDS = {"modelnet40": (2.5e-5, 2e-3), "scanobjectnn": (2.5e-4, 1e-3), "shapenetpart": (1.5e-4, 1.5e-2)}


def _trained_like(family):
    """The family's small model (256 points, keep_unused as released) with calibrated, then
    perturbed, parameters and statistics; dropout off, so that both models see the same values."""
    name, kw = FAMILIES[family]
    torch.manual_seed(0)
    model = create_model(name, num_points=256, keep_unused=True, **kw)
    with torch.no_grad():
        model(*sample_inputs(model, 4, torch.Generator().manual_seed(1)))
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
    return perturb_(model, seed=0).train()


def _training_step(model, inputs, dtype):
    """Forward and backward in training mode in ``dtype``, against a fixed random projection of
    the output: the output (float64)."""
    inputs = [t.to(dtype) if t.is_floating_point() else t for t in inputs]
    if hasattr(model, "category_map"):  # the segmenter's one-hot category is float32: cast it
        model.category_map.register_forward_pre_hook(lambda m, args: tuple(a.to(dtype) for a in args))
    out = model.to(dtype).train()(*inputs)
    up = torch.randn(out.shape, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    (out * up.to(dtype)).sum().backward()
    return out.detach().double()


def _errors(pairs, oracle_pairs):
    """Relative error of each paired tensor (its gradient for a parameter, else its value, e.g.
    the running statistics after the step) against the oracle's, by name. A gradient's error is
    relative to its own norm or 1e-3 of the largest gradient norm, whichever is larger: gradients
    that vanish exactly (a bias followed by batch norm with batch statistics, MAA's beta before a
    linear tail) are then bounded by the scale of the others."""
    def value(t):
        return (t.grad if isinstance(t, torch.nn.Parameter) else t).double().flatten()
    floor = 1e-3 * max(float(value(r).norm()) for _, r in oracle_pairs if isinstance(r, torch.nn.Parameter))
    errors = {}
    for (name, got), (_, want) in zip(pairs, oracle_pairs):
        if want.is_floating_point():
            scale = max(float(value(want).norm()), floor if isinstance(want, torch.nn.Parameter) else 1e-30)
            errors[name] = float((value(got) - value(want)).norm()) / scale
    return errors


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_fast_equals_reference_in_training_mode_every_gradient(family):
    """Training mode at trained-like values: the fast model's output, the gradient of every
    parameter (MAA, surface embeddings, spatial encodings, residual blocks, heads, decoder) and
    the running statistics after the step, against the literal reference: in float64 to
    ``F64_BOUND``, and the fast model in float32 against the float64 reference to the family's
    ``F32_BOUNDS``."""
    fast = _trained_like(family)
    ref = reference_from(fast)
    inputs = sample_inputs(fast, 3, torch.Generator().manual_seed(2))
    runs = {}
    for dtype in (torch.float64, torch.float32):
        f, r = copy.deepcopy(fast), copy.deepcopy(ref)
        outs = _training_step(f, inputs, dtype), _training_step(r, inputs, dtype)
        names = {id(t): n for n, t in [*f.named_parameters(), *f.named_buffers()]}
        pairs = tensor_pairs(r, f)
        runs[dtype] = outs, [(names[id(a)], a) for a, _ in pairs], [(names[id(a)], b) for a, b in pairs]
        paired = {id(a) for a, _ in pairs}
        idle = [n for n, p in f.named_parameters() if id(p) not in paired]
        assert all(p.grad is None for n, p in f.named_parameters() if id(p) not in paired), idle
        assert all(p.grad is not None for n, p in f.named_parameters() if id(p) in paired)
    (fast64, ref64), fast64_pairs, ref64_pairs = runs[torch.float64]
    (fast32, _), fast32_pairs, _ = runs[torch.float32]
    assert len(fast64_pairs) > 100
    assert float((fast64 - ref64).norm() / ref64.norm()) < F64_BOUND
    worst = max(_errors(fast64_pairs, ref64_pairs).items(), key=lambda kv: kv[1])
    assert worst[1] < F64_BOUND, worst
    forward_bound, gradient_bound = F32_BOUNDS[family]
    assert float((fast32 - ref64).norm() / ref64.norm()) < forward_bound
    worst = max(_errors(fast32_pairs, ref64_pairs).items(), key=lambda kv: kv[1])
    assert worst[1] < gradient_bound, worst
