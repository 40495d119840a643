"""The CUDA path: every op and both models on CUDA tensors give the CPU results (skipped without CUDA)."""

import pytest
import torch

from pointenet.models import create_model
from pointenet.ops import farthest_point_sample, gather, knn, normal_curvature, pose, three_nn_interpolate

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def test_ops_on_cuda_match_cpu():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 500, 3, generator=g)
    cu = xyz.cuda()
    assert torch.equal(farthest_point_sample(cu, 64).cpu(), farthest_point_sample(xyz, 64, backend="torch"))
    d, i = knn(cu, cu, 8)
    d0, i0 = knn(xyz, xyz, 8)
    assert torch.allclose(d.cpu(), d0, atol=1e-5)
    assert torch.equal(gather(cu, i).cpu(), gather(xyz, i0))
    n, c = normal_curvature(gather(cu, i))
    n0, c0 = normal_curvature(gather(xyz, i0))
    assert torch.allclose(c.cpu(), c0, atol=1e-5) and torch.allclose(n.cpu().abs(), n0.abs(), atol=1e-4)
    assert torch.allclose(pose(cu, 12).cpu(), pose(xyz, 12), atol=1e-5)
    f = torch.rand(2, 500, 4, generator=g)
    assert torch.allclose(three_nn_interpolate(cu, cu[:, :100], f[:, :100].cuda()).cpu(),
                          three_nn_interpolate(xyz, xyz[:, :100], f[:, :100]), atol=1e-5)


@pytest.mark.parametrize("preset", ["modelnet40", "shapenetpart"])
def test_models_on_cuda_match_cpu(preset):
    torch.manual_seed(0)
    model = create_model(preset=preset).eval()
    n = model.num_points
    x = torch.rand(2, n, 6 if preset == "shapenetpart" else 3)
    args = (x, torch.tensor([0, 3])) if preset == "shapenetpart" else (x,)
    with torch.no_grad():
        ref = model(*args)
        out = model.cuda()(*[a.cuda() for a in args]).cpu()
    assert ((out - ref).abs().max() / ref.abs().max()) < 1e-4


@pytest.mark.parametrize("amp", ["off", "bf16", "fp16"])
def test_training_on_cuda_with_mixed_precision(tmp_path, amp):
    """The trainer on CUDA (train.device=cuda) with each autocast mode: finite losses that fall."""
    from conftest import TINY
    from pointenet.engine.config import load_config
    from pointenet.engine.trainer import Trainer

    cfg = load_config(None, None, [*TINY, "train.epochs=3", "train.device=cuda", f"train.amp={amp}"])
    metrics = Trainer(cfg, tmp_path, progress=False).fit()
    import csv
    losses = [float(r["train_loss"]) for r in csv.DictReader(open(tmp_path / "log.csv"))]
    assert all(torch.isfinite(torch.tensor(losses))) and losses[-1] < losses[0]
    assert 0.0 <= metrics["test_oa"] <= 1.0


def test_knn_ties_on_cuda_match_cpu():
    """Integer coordinates: exact distances on both devices and many exact ties, which the
    canonical tie order (lower index first) makes equal index by index."""
    xyz = torch.randint(0, 5, (2, 300, 3), generator=torch.Generator().manual_seed(3)).float()
    d, i = knn(xyz.cuda(), xyz.cuda(), 10)
    d0, i0 = knn(xyz, xyz, 10)
    assert torch.equal(d.cpu(), d0) and torch.equal(i.cpu(), i0)


def test_fused_training_step_on_cuda_matches_cpu():
    """The fused training kernels (eq. 4, residual block + pooling, batch norm) on CUDA: the same
    loss and parameter gradients as on the CPU."""
    torch.manual_seed(0)
    model = create_model("pointenet-cls", num_classes=5, num_points=256, embed_dim=12, k=10,
                         surface_neighbours=(10, 6, None, None), head_dims=(32, 16), dropout=0.0).train()
    x = torch.rand(3, 256, 3, generator=torch.Generator().manual_seed(1))
    target = torch.tensor([0, 3, 1])
    grads = []
    for dev in ("cpu", "cuda"):
        m = model.to(dev)
        m.zero_grad()
        torch.nn.functional.cross_entropy(m(x.to(dev)), target.to(dev)).backward()
        grads.append(torch.cat([p.grad.flatten().cpu() for p in m.parameters() if p.grad is not None]))
    assert (grads[0] - grads[1]).norm() / grads[0].norm() < 1e-3
