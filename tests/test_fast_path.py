"""The fast models against the literal reference (same weights, eval and train mode), the fused
batch norm against autograd, chunked evaluation, and folded batch norm caching."""

import pytest
import torch

from pointenet.benchmarks.reference import reference_from
from pointenet.models import create_model
from pointenet.nn import layers
from pointenet.nn.mge import MLGA


def _calibrated(**kw):
    torch.manual_seed(0)
    model = create_model("pointenet-cls", num_classes=7, num_points=256, embed_dim=12, k=10,
                         surface_neighbours=(10, 6, None, None), head_dims=(32, 16), **kw)
    with torch.no_grad():
        model(torch.rand(4, 256, 3))  # non-trivial running statistics
    return model


@pytest.mark.parametrize("tail", ["residual", "linear", "none"])
def test_fast_equals_literal_reference_eval(tail):
    fast = _calibrated(maa_tail=tail, keep_unused=True).eval()
    ref = reference_from(fast).eval()
    x = torch.rand(3, 256, 3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = fast(x), ref(x)
    assert ((a - b).abs().max() / b.abs().max()) <= 1e-4


def test_fast_equals_reference_in_training_mode_gradients():
    fast = _calibrated(maa_tail="residual").train()
    ref = reference_from(fast).train()
    for m in (fast, ref):
        for mod in m.modules():
            if isinstance(mod, torch.nn.Dropout):
                mod.p = 0.0
    x = torch.rand(3, 256, 3, generator=torch.Generator().manual_seed(2))
    a, b = fast(x), ref(x)
    assert torch.allclose(a, b, rtol=1e-3, atol=1e-3)
    a.square().sum().backward()
    b.square().sum().backward()
    ga = fast.encoder.stages[0].spatial.linear.linear.weight.grad
    gb = ref.mge.stages[0].linear1[0].weight.grad.squeeze(-1)
    assert (ga - gb).norm() / gb.norm() < 1e-2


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
    monkeypatch.setattr(layers, "_CHUNK_BYTES", 1024)  # 256-row blocks
    torch.manual_seed(0)
    x = torch.randn(1000, 6, dtype=torch.double, requires_grad=True)
    w = torch.rand(6, dtype=torch.double, requires_grad=True)
    b = torch.randn(6, dtype=torch.double, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: layers._TrainBatchNormAct.apply(x, w, b, 1e-5, relu, False)[0],
                                    (x, w, b))
    bn, bn_ref = torch.nn.BatchNorm1d(6).double(), torch.nn.BatchNorm1d(6).double()
    y = layers.batch_norm_rows(x, bn, relu=relu)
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
