"""Models: exact preset parameter counts, invariances, the eq. 4 fast path against the literal
formula, geometry-branch switches, Point-NN, and clear errors on bad input."""

import pytest
import torch

from pointenet.models import create_model
from pointenet.nn import SpatialEncoding, normalise_offsets
from pointenet.ops import gather, pose

SMALL = dict(num_classes=5, num_points=256, embed_dim=12, k=8, reducers=(2, 2, 2), dim_expansion=(2, 2, 1),
             blocks=(1, 1, 1), surface_neighbours=(8, 4, None), head_dims=(32,), maa_tail="linear")


def n_params(m):
    return sum(p.numel() for p in m.parameters() if p.requires_grad)


@pytest.mark.parametrize("preset,count", [("modelnet40", 1_162_456), ("scanobjectnn", 4_702_931),
                                          ("shapenetpart", 8_685_232)])
def test_preset_parameter_counts(preset, count):
    assert n_params(create_model(preset=preset)) == count


def test_permutation_invariance_eval():
    torch.manual_seed(0)
    model = create_model("pointenet-cls", **SMALL).eval()
    x = torch.rand(3, 256, 3)
    perm = torch.cat([torch.zeros(1, dtype=torch.long), torch.randperm(255) + 1])  # FPS starts at index 0
    with torch.no_grad():
        assert torch.allclose(model(x), model(x[:, perm]), atol=1e-5)


def test_output_independent_of_batch_mates():
    torch.manual_seed(0)
    model = create_model("pointenet-cls", **SMALL).eval()
    x = torch.rand(4, 256, 3)
    with torch.no_grad():
        assert torch.allclose(model(x)[1:2], model(x[1:2]), atol=1e-5)


def test_spatial_encoding_matches_literal_eq4():
    torch.manual_seed(0)
    enc = SpatialEncoding(6, 12, 1000.0, 100.0).eval()
    with torch.no_grad():  # every batch-norm tensor away from its initial value
        enc.linear.bn.running_mean.uniform_(-1, 1)
        enc.linear.bn.running_var.uniform_(0.5, 2)
        enc.linear.bn.weight.uniform_(0.5, 1.5)
        enc.linear.bn.bias.uniform_(-0.5, 0.5)
    feat, ctr, xyz = torch.rand(2, 30, 6), torch.randint(0, 30, (2, 10)), torch.rand(2, 30, 3)
    nbr = torch.randint(0, 30, (2, 10, 5))
    xyz64 = xyz.double()  # the oracle's PosE in float64 (float32 sines of the offsets lose ~1e-5)
    offsets = normalise_offsets(gather(xyz64, nbr) - gather(xyz64, ctr).unsqueeze(-2))
    cat = torch.cat([gather(feat, nbr), gather(feat, ctr).unsqueeze(2).expand(-1, -1, 5, -1)], -1)
    lin = enc.linear
    f = torch.relu(lin.bn(lin.linear(cat.reshape(-1, 12))).reshape(2, 10, 5, 12))
    w = pose(offsets, 12, 1000.0, 100.0).float()
    w2 = pose(normalise_offsets(gather(xyz64, nbr) - gather(xyz64, ctr).unsqueeze(-2), "maxabs"), 12, 1000.0, 100.0).float()
    # PosE's phases reach ~300 rad: the float32 standard deviation of the offsets (relative error
    # ~4e-8) moves a weight by up to ~1.2e-5, and (f + w) w by up to 2.7e-5 with this affine
    with torch.no_grad():
        assert torch.allclose(enc(xyz, feat, ctr, nbr), (f + w) * w, rtol=0, atol=5e-5)
        assert torch.allclose(enc(xyz, feat, ctr, nbr, "maxabs"), (f + w2) * w2, rtol=0, atol=5e-5)


@pytest.mark.parametrize("branches,aggregation", [
    (["spatial"], "maa"), (["spatial", "normal"], "maa"), (["spatial", "curvature"], "maa"),
    (["spatial", "normal", "curvature"], "concat"), (["spatial", "normal", "curvature"], "maa"),
    (["normal", "curvature"], "maa")])
def test_table5_rows_build_and_run(branches, aggregation):
    torch.manual_seed(0)
    model = create_model("pointenet-cls", branches=branches, aggregation=aggregation, **SMALL)
    model(torch.rand(2, 256, 3)).sum().backward()
    stage = model.encoder.stages[0]
    assert sorted(stage.embed.keys()) == sorted(b for b in branches if b != "spatial")
    assert stage.spatial.use_pose == ("spatial" in branches)
    unused = [n for n, p in model.named_parameters() if p.grad is None]
    assert unused == []


def test_keep_unused_allocates_release_layout_without_gradients():
    torch.manual_seed(0)
    model = create_model("pointenet-cls", keep_unused=True, **SMALL)
    model(torch.rand(2, 256, 3)).sum().backward()
    unused = {n.split(".")[2] for n, p in model.named_parameters() if p.grad is None}
    assert unused == {"2"}  # only the last stage (no surface neighbours) holds idle parameters


def test_surface_embedding_pose_is_parameter_free():
    a = create_model("pointenet-cls", **SMALL)
    b = create_model("pointenet-cls", surface_embedding="pose", **SMALL)
    assert n_params(a) - n_params(b) == 2 * (3 * 24 + 2 * 24) + 2 * (3 * 48 + 2 * 48)


def test_segmenter_shapes_and_category_forms():
    torch.manual_seed(0)
    model = create_model("pointenet-partseg", num_parts=6, num_categories=3, num_points=512, embed_dim=12, k=8,
                         reducers=(4, 4), dim_expansion=(2, 2), blocks=(1, 1), surface_neighbours=(8, None),
                         decoder_dims=(24, 16), decoder_blocks=(1, 1)).eval()
    x = torch.rand(2, 512, 6)
    cat = torch.tensor([0, 2])
    with torch.no_grad():
        out = model(x, cat)
        assert out.shape == (2, 512, 6)
        assert torch.allclose(out, model(x, torch.nn.functional.one_hot(cat, 3).float()))
    with pytest.raises(ValueError, match="category"):
        model(x, torch.tensor([0, 5]))
    with pytest.raises(ValueError, match="normals"):
        model(torch.rand(2, 512, 3), cat)


def test_point_nn_is_training_free_and_classifies():
    from pointenet.data.synthetic import SyntheticShapes

    model = create_model("point-nn", num_classes=12, embed_dim=24, num_stages=3, k=16)
    assert n_params(model) == 0
    train = SyntheticShapes("train", size=120, n_points=256)
    test = SyntheticShapes("test", size=60, n_points=256)
    stack = lambda ds: (torch.stack([ds[i]["points"] for i in range(len(ds))]),  # noqa: E731
                        torch.stack([ds[i]["label"] for i in range(len(ds))]))
    (xtr, ytr), (xte, yte) = stack(train), stack(test)
    with torch.no_grad():
        model.memorize(model.encode(xtr), ytr)
        acc = (model(xte).argmax(-1) == yte).float().mean()
    assert acc > 3 / 12  # chance is 1/12


def test_point_nn_gamma_selection_and_integration_oracle():
    """Label integration equals exp(-gamma (1 - cos)) @ onehot up to a per-row factor, and
    select_gamma picks the grid value whose accuracy a brute-force loop finds best."""
    torch.manual_seed(0)
    model = create_model("point-nn", num_classes=3, embed_dim=24, num_stages=3, k=16)
    mem, lab = torch.randn(30, 8), torch.randint(0, 3, (30,))
    model.memorize(mem, lab)
    q, ql = torch.randn(20, 8), torch.randint(0, 3, (20,))
    cos = torch.nn.functional.normalize(q, dim=-1) @ torch.nn.functional.normalize(mem, dim=-1).T
    grid = [0.5, 3.0, 30.0, 300.0]
    accs = []
    for g in grid:
        want = torch.exp(-g * (1 - cos.double())) @ torch.nn.functional.one_hot(lab, 3).double()
        got = model.integrate(q, g).double()
        assert torch.allclose(got / got.sum(-1, keepdim=True), want / want.sum(-1, keepdim=True), atol=1e-4)
        accs.append(float((want.argmax(-1) == ql).double().mean()))
    assert model.select_gamma(q, ql, grid) == grid[accs.index(max(accs))] == model.gamma
    assert model.integrate(q, 1e6).isfinite().all() and (model.integrate(q, 1e6).amax(-1) >= 1).all()


@pytest.mark.parametrize("bad,match", [
    (torch.full((1, 256, 3), float("nan")), "NaN"),
    (torch.rand(1, 20, 3), "too few points"),
    (torch.rand(256, 3), r"\[B, N, 3\+\]"),
    (torch.randint(0, 5, (1, 256, 3)), "floating point")])
def test_bad_input_clear_errors(bad, match):
    model = create_model("pointenet-cls", **SMALL).eval()
    with pytest.raises(ValueError, match=match):
        model(bad)


def test_create_model_errors():
    with pytest.raises(ValueError, match="unknown preset"):
        create_model(preset="nope")
    with pytest.raises(ValueError, match="unknown model"):
        create_model("nope")
    with pytest.raises(ValueError, match="bad arguments"):
        create_model("pointenet-cls", nonsense=1)
    with pytest.raises(ValueError, match="stages"):
        create_model("pointenet-cls", reducers=(2, 2), dim_expansion=(2, 2, 2))
