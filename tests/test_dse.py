"""Scene level: the distance-aware focal loss (eq. 8) and the focal loss against hand-computed
formulas, their edge cases, the DSE module, SceneMGE row alignment against a brute-force 3-NN
oracle, the plug-in modes, and a tiny overfitting run on a toy LiDAR scene."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pointenet.models.scene import SCENE_SIZES, PointeNetPlugin, SceneMGE
from pointenet.nn.dse import DSE, DistanceFactor, dse_loss, distance_focal_loss, focal_loss

# A small scene encoder: 3 stages, 512 -> 128 -> 32 -> 8 centres for 512 points.
TINY = dict(num_points=512, embed_dim=12, k=8, reducers=(4, 4, 4), dim_expansion=(2, 2, 1), blocks=(1, 1, 1),
            surface_neighbours=(8, 8, None), decoder_dims=(48, 32, 32), decoder_blocks=(0, 1, 1))


def n_params(m):
    return sum(p.numel() for p in m.parameters() if p.requires_grad)


def lidar_frame(n, batch=1, seed=0, reflectance=True):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(batch, n, 2, generator=g) * torch.tensor([70.0, 80.0]) - torch.tensor([0.0, 40.0])
    z = torch.randn(batch, n, 1, generator=g) * 0.5 - 1.0
    cols = [xy, z] + ([torch.rand(batch, n, 1, generator=g)] if reflectance else [])
    return torch.cat(cols, -1)


# ---------------------------------------------------------------------------------- losses ----

def _sigmoid(z):
    return 1 / (1 + math.exp(-z))


def _hand_eq8(z, y, d, alpha=None):
    p = _sigmoid(z)
    pt = p if y == 1 else 1 - p
    a = 1.0 if alpha is None else (alpha if y == 1 else 1 - alpha)
    return -a * d * (1 - pt) ** (1 / d) * math.log(pt)


def _hand_focal(z, y, gamma, alpha):  # torchvision.ops.sigmoid_focal_loss, written out
    p = _sigmoid(z)
    ce = -(y * math.log(p) + (1 - y) * math.log(1 - p))
    pt = p * y + (1 - p) * (1 - y)
    loss = ce * (1 - pt) ** gamma
    if alpha is not None and alpha >= 0:
        loss *= alpha * y + (1 - alpha) * (1 - y)
    return loss


CASES = [(z, y, d) for z in (-3.0, -0.7, 0.0, 0.4, 2.5) for y in (0, 1) for d in (0.2, 0.5, 0.9, 1.0)]


def test_distance_focal_loss_matches_hand_formula():
    z = torch.tensor([c[0] for c in CASES], dtype=torch.float64)
    y = torch.tensor([c[1] for c in CASES])
    d = torch.tensor([c[2] for c in CASES], dtype=torch.float64)
    got = distance_focal_loss(z, y, d, reduction="none")
    want = torch.tensor([_hand_eq8(*c) for c in CASES], dtype=torch.float64)
    assert torch.allclose(got, want, rtol=1e-12, atol=1e-14)
    assert torch.allclose(distance_focal_loss(z, y, d), want.mean(), rtol=1e-12)
    assert torch.allclose(distance_focal_loss(z, y, d, reduction="sum"), want.sum(), rtol=1e-12)
    got_a = distance_focal_loss(z, y, d, alpha=0.3, reduction="none")
    want_a = torch.tensor([_hand_eq8(*c, alpha=0.3) for c in CASES], dtype=torch.float64)
    assert torch.allclose(got_a, want_a, rtol=1e-12, atol=1e-14)


def test_distance_focal_loss_scalar_d_and_float32():
    z, y = torch.tensor([0.5, -1.5, 2.0]), torch.tensor([1.0, 1.0, 0.0])
    want = [_hand_eq8(float(a), int(b), 0.5) for a, b in zip(z, y)]
    assert np.allclose(distance_focal_loss(z, y, 0.5, reduction="none").numpy(), want, rtol=1e-5)


@pytest.mark.parametrize("gamma", [1.0, 2.0, 4.0])
def test_distance_focal_loss_is_scaled_focal_loss_at_d_one_over_gamma(gamma):
    g = torch.Generator().manual_seed(1)
    z = torch.randn(200, generator=g, dtype=torch.float64) * 3
    y = (torch.rand(200, generator=g) < 0.3).long()
    ours = distance_focal_loss(z, y, torch.full_like(z, 1 / gamma), reduction="none")
    assert torch.allclose(ours, focal_loss(z, y, gamma=gamma, alpha=None, reduction="none") / gamma, rtol=1e-12)
    # with the same class weight on both
    ours_a = distance_focal_loss(z, y, 1 / gamma, alpha=0.25, reduction="none")
    assert torch.allclose(ours_a, focal_loss(z, y, gamma=gamma, alpha=0.25, reduction="none") / gamma, rtol=1e-12)


@pytest.mark.parametrize("gamma,alpha", [(2.0, 0.25), (0.0, None), (1.5, 0.6), (3.0, -1.0)])
def test_focal_loss_matches_torchvision_formula(gamma, alpha):
    cases = [(z, y) for z in (-4.0, -1.0, -0.1, 0.0, 0.8, 3.3) for y in (0, 1)]
    z = torch.tensor([c[0] for c in cases], dtype=torch.float64)
    y = torch.tensor([c[1] for c in cases], dtype=torch.float64)
    want = torch.tensor([_hand_focal(a, b, gamma, alpha) for a, b in cases], dtype=torch.float64)
    assert torch.allclose(focal_loss(z, y, gamma, alpha, reduction="none"), want, rtol=1e-12, atol=1e-15)
    assert torch.allclose(focal_loss(z, y, gamma, alpha), want.mean(), rtol=1e-12)


def test_focal_loss_gamma0_is_bce():
    g = torch.Generator().manual_seed(2)
    z, y = torch.randn(50, generator=g) * 5, (torch.rand(50, generator=g) < 0.5).float()
    assert torch.allclose(focal_loss(z, y, gamma=0.0, alpha=None), F.binary_cross_entropy_with_logits(z, y),
                          rtol=1e-5)


@pytest.mark.parametrize("d_value", [0.0, 1e-12, 1e-6, 0.3, 1.0])
def test_losses_finite_on_edge_cases(d_value):
    z = torch.tensor([-100.0, -30.0, -5.0, 0.0, 5.0, 30.0, 100.0]).repeat(2)
    y = torch.tensor([0.0] * 7 + [1.0] * 7)  # p_t -> 0 and p_t -> 1 at both ends
    z.requires_grad_(True)
    d = torch.full_like(z, d_value, requires_grad=True)
    loss = distance_focal_loss(z, y, d, reduction="none")
    assert torch.isfinite(loss).all() and (loss >= 0).all()
    loss.sum().backward()
    assert torch.isfinite(z.grad).all() and torch.isfinite(d.grad).all()
    # p_t -> 1 costs (almost) nothing; p_t -> 0 costs about d * |z| (the factor (1 - p_t)^(1/d) is 1)
    easy = torch.tensor([0, 1, 2, 11, 12, 13])
    assert (loss[easy] < 1e-2).all()
    dd = max(d_value, 1e-6)
    assert torch.allclose(loss[[6, 7]], torch.tensor([100.0 * dd] * 2), rtol=1e-4)
    zf = z.detach().clone().requires_grad_(True)
    fl = focal_loss(zf, y, gamma=2.0, alpha=0.25, reduction="none")
    fl.sum().backward()
    assert torch.isfinite(fl).all() and torch.isfinite(zf.grad).all()


def test_eq8_decreases_with_d_everywhere():
    """Why d is not trained through eq. 8: dL/dd > 0 for every logit, so it would collapse to 0."""
    z = torch.linspace(-8, 8, 41, dtype=torch.float64).repeat(2)
    y = torch.cat([torch.zeros(41), torch.ones(41)])
    d = torch.linspace(0.05, 1.0, 82, dtype=torch.float64).requires_grad_(True)
    distance_focal_loss(z, y, d, reduction="sum").backward()
    assert (d.grad > 0).all()


def test_losses_reject_bad_targets():
    with pytest.raises(ValueError, match="0 .*or 1"):
        distance_focal_loss(torch.zeros(3), torch.tensor([0.0, 0.5, 1.0]), 0.5)
    with pytest.raises(ValueError, match="shape"):
        focal_loss(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match="reduction"):
        focal_loss(torch.zeros(3), torch.zeros(3), reduction="avg")


# ------------------------------------------------------------------------------------- DSE ----

def test_dse_shapes_and_ranges():
    torch.manual_seed(0)
    dse = DSE(20, dims=(16, 16, 8), d_min=0.25, max_range=70.0)
    feat, xyz = torch.randn(2, 300, 20), lidar_frame(300, batch=2)[..., :3] * 1.5  # some points past 70 m
    out = dse(feat, xyz)
    assert out.features.shape == (2, 300, 8) and out["logits"].shape == (2, 300)
    assert torch.allclose(out.prob, torch.sigmoid(out.logits))
    assert ((out.prob >= 0) & (out.prob <= 1)).all()
    d = out.distance_factor
    assert d.shape == (2, 300) and ((d >= 0.25 - 1e-6) & (d <= 1 + 1e-6)).all()
    assert out.distance_logits.shape == (2, 300, 8) and out.distance_target.shape == (2, 300, 8)
    no_d = DSE(20, dims=(16, 16, 8), distance=False)(feat, xyz)
    assert no_d.distance_factor is None and no_d.features.shape == (2, 300, 8)
    with pytest.raises(ValueError, match="features"):
        dse(torch.randn(2, 300, 19), xyz)


def test_distance_target_two_hot_expectation():
    branch = DistanceFactor(bins=6, d_min=0.2, max_range=50.0)
    r = torch.tensor([0.0, 3.0, 10.0, 24.9, 49.99, 50.0, 80.0])
    xyz = torch.stack([r * 0.6, -r * 0.8, torch.zeros_like(r)], -1)  # planar range r
    tgt = branch.target(xyz)
    assert torch.allclose(tgt.sum(-1), torch.ones(7)) and (tgt >= 0).all() and ((tgt > 0).sum(-1) <= 2).all()
    want = 0.2 + 0.8 * (r / 50).clamp(max=1)
    assert torch.allclose(branch.target_value(xyz), want, atol=1e-6)
    assert torch.allclose((tgt * branch.values).sum(-1), want, atol=1e-6)
    # the same branch on points in a camera-like frame whose ground plane is (x, z)
    cam = DistanceFactor(bins=6, d_min=0.2, max_range=50.0, plane_axes=(0, 2))
    cam.load_state_dict(branch.state_dict())
    xyz_cam = xyz[..., [0, 2, 1]]
    assert torch.equal(cam.target(xyz_cam), tgt) and torch.equal(cam(xyz_cam)[0], branch(xyz)[0])
    with pytest.raises(ValueError, match="plane_axes"):
        DistanceFactor(plane_axes=(1, 1))


def test_distance_branch_learns_range_map():
    torch.manual_seed(0)
    branch = DistanceFactor(hidden=32, bins=8, d_min=0.25, max_range=70.0)
    opt = torch.optim.Adam(branch.parameters(), lr=0.02)
    xyz = lidar_frame(2048)[..., :3]
    for _ in range(300):
        _, logits = branch(xyz)
        loss = branch.loss(logits, branch.target(xyz))
        opt.zero_grad()
        loss.backward()
        opt.step()
    test = lidar_frame(1000, seed=5)[..., :3]
    with torch.no_grad():
        d, _ = branch(test)
    err = (d - branch.target_value(test)).abs()
    assert err.mean() < 0.03 and err.max() < 0.15
    near, far = test[..., :2].norm(dim=-1) < 15, test[..., :2].norm(dim=-1) > 55
    assert d[near].max() < d[far].min()  # far points get the larger factor


def test_dse_loss_masks_normalises_and_detaches_d():
    torch.manual_seed(0)
    dse = DSE(10, dims=(8, 8, 8))
    feat, xyz = torch.randn(2, 64, 10), lidar_frame(64, batch=2)[..., :3]
    labels = (torch.rand(2, 64) < 0.3).long()
    labels[0, :5] = -1  # ignored
    out = dse(feat, xyz)
    terms = dse_loss(out, labels)
    valid = labels >= 0
    per = distance_focal_loss(out.logits, labels.clamp(min=0), out.distance_factor.detach(), reduction="none")
    want_seg = (per * valid).sum() / (labels == 1).sum()
    assert torch.allclose(terms["seg_loss"], want_seg)
    want_d = DistanceFactor.loss(out.distance_logits, out.distance_target)
    assert torch.allclose(terms["distance_loss"], want_d)
    assert torch.allclose(terms["loss"], want_seg + want_d)
    mean = dse_loss(out, labels, normalise="mean")["seg_loss"]
    assert torch.allclose(mean, (per * valid).sum() / valid.sum())
    # eq. 8 sends no gradient into the distance branch
    terms["seg_loss"].backward()
    assert all(p.grad is None for p in dse.distance.parameters())
    assert dse.classifier.weight.grad is not None
    # ... while the total loss trains it through the cross-entropy
    dse_loss(dse(feat, xyz), labels)["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in dse.distance.parameters())
    # without the distance term: the standard focal loss
    nod = dse_loss(out, labels, use_distance=False)
    fl = focal_loss(out.logits, labels.clamp(min=0), 2.0, 0.25, reduction="none")
    assert torch.allclose(nod["seg_loss"], (fl * valid).sum() / (labels == 1).sum())
    assert nod["distance_loss"] == 0


# -------------------------------------------------------------------------------- SceneMGE ----

def test_scene_mge_shapes_finite_and_channels():
    torch.manual_seed(0)
    m = SceneMGE(in_channels=4, **TINY).eval()
    x = lidar_frame(600, batch=2)
    with torch.no_grad():
        f = m(x)
    assert f.shape == (2, 600, m.out_channels) and torch.isfinite(f).all()
    m3 = SceneMGE(in_channels=3, **TINY).eval()
    with torch.no_grad():  # a reflectance column is ignored by an xyz-only encoder
        assert torch.allclose(m3(x), m3(x[..., :3]))
    with pytest.raises(ValueError, match="reflectance"):
        m(x[..., :3])
    with pytest.raises(ValueError, match="too few points"):
        m(lidar_frame(100))
    bad = x.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m(bad)
    with pytest.raises(ValueError, match="multiples of 6"):
        SceneMGE(**{**TINY, "embed_dim": 16})


def test_scene_mge_rows_follow_input_permutation():
    torch.manual_seed(0)
    m = SceneMGE(**TINY).eval()
    x = lidar_frame(700)
    perm = torch.cat([torch.zeros(1, dtype=torch.long), torch.randperm(699) + 1])  # FPS starts at index 0
    with torch.no_grad():
        assert torch.allclose(m(x)[:, perm], m(x[:, perm]), atol=1e-4)


def _brute_three_nn(dense, sparse, feat):
    """Inverse squared-distance weights over the 3 nearest sparse points, by plain numpy loops."""
    out = np.zeros((dense.shape[0], feat.shape[1]))
    for i, p in enumerate(dense):
        d2 = ((sparse - p) ** 2).sum(1)
        nn3 = np.argsort(d2)[:3]
        w = 1 / (d2[nn3] + 1e-8)
        out[i] = (w[:, None] * feat[nn3]).sum(0) / w.sum()
    return out


def _final_step(m, x):
    """Inputs of the last feature-propagation step (``xyz, skip, src_xyz, src_feat``) and of its
    fuse layer (``concat(skip, interpolated)``), captured by hooks during ``m(x)``."""
    got = {}
    h1 = m.decoder[-1].register_forward_hook(lambda mod, inp, out: got.update(fp=inp))  # (returns None)
    h2 = m.decoder[-1].fuse.register_forward_hook(lambda mod, inp, out: got.update(fuse=inp[0]))
    with torch.no_grad():
        out = m(x)
    h1.remove()
    h2.remove()
    return got["fp"], got["fuse"], out


def test_scene_mge_final_interpolation_matches_brute_force_oracle():
    torch.manual_seed(0)
    m = SceneMGE(**TINY).eval()
    x = lidar_frame(512)  # N = the configured frame size
    with torch.no_grad():
        levels = m.encode(x)
        embedded = m.encoder.embed(x)
    (xyz, skip, src_xyz, src_feat), fuse_in, out = _final_step(m, x)
    assert out.shape == (1, 512, m.out_channels)
    assert torch.equal(xyz, x[..., :3]) and torch.equal(src_xyz, levels[1][0])
    c = skip.shape[-1]
    assert torch.allclose(fuse_in[..., :c], embedded, atol=1e-5)  # skip rows are the input points' rows
    want = _brute_three_nn(x[0, :, :3].double().numpy(), src_xyz[0].double().numpy(),
                           src_feat[0].double().numpy())
    assert np.allclose(fuse_in[0, :, c:].numpy(), want, atol=1e-4)


def test_scene_mge_keeps_every_point_in_first_stage_rows_exact():
    """With the first stage keeping all N points (reducer 1), the final interpolation at each input
    point returns the first-level feature of that very point (FPS reorders; rows must not)."""
    torch.manual_seed(0)
    # float64: in float32 the squared distances of points ~70 m from the sensor carry ~1e-3 m^2 of
    # cancellation error (|a|^2 + |b|^2 - 2ab), enough to blur the weight of a coincident point
    m = SceneMGE(**{**TINY, "reducers": (1, 4, 4)}).double().eval()
    x = lidar_frame(300).double()
    (xyz, skip, src_xyz, src_feat), fuse_in, _ = _final_step(m, x)
    assert src_xyz.shape[1] == 300 and not torch.equal(src_xyz, xyz)  # same points, FPS order
    match = torch.cdist(xyz[0].double(), src_xyz[0].double()).argmin(1)  # level-1 row of input point i
    assert match.unique().numel() == 300 and torch.equal(src_xyz[0, match], xyz[0])
    assert torch.allclose(fuse_in[0, :, skip.shape[-1]:], src_feat[0, match], atol=1e-6)


# ---------------------------------------------------------------------------------- plug-in ----

def test_size_parameter_counts():
    counts = {(s, mode): n_params(PointeNetPlugin(mode=mode, size=s))
              for s in SCENE_SIZES for mode in ("mge", "mge_dse", "mge_dse_nod")}
    assert counts[("kitti", "mge_dse")] == 1_432_407  # the paper's "1.4 M" extra cost
    assert counts[("kitti", "mge")] == 1_398_254
    assert counts[("slim", "mge_dse")] == 84_453
    assert counts[("kitti", "mge_dse")] - counts[("kitti", "mge_dse_nod")] == 32 * 2 + 32 + 32 * 8 + 8


@pytest.mark.parametrize("mode", ["mge", "mge_dse", "mge_dse_nod"])
def test_plugin_modes(mode):
    torch.manual_seed(0)
    plug = PointeNetPlugin(mode=mode, size="slim", in_channels=4, mge=TINY)
    x = lidar_frame(512, batch=2)
    labels = (torch.rand(2, 512) < 0.2).long()
    out = plug(x)
    assert out["features"].shape == (2, 512, plug.out_channels)
    assert torch.isfinite(out["features"]).all()
    loss = plug.loss(out, labels)
    assert loss.dim() == 0 and torch.isfinite(loss)
    if mode == "mge":
        assert out["seg_logits"] is None and out["distance_factor"] is None and loss == 0
        assert plug.out_channels == plug.mge.out_channels
        return
    assert out["seg_logits"].shape == (2, 512)
    assert torch.equal(out["features"], torch.cat([out["geometric"], out["dse"].features], -1))
    if mode == "mge_dse":
        d = out["distance_factor"]
        assert d.shape == (2, 512) and ((d >= 0) & (d <= 1)).all()
        assert torch.allclose(loss, dse_loss(out["dse"], labels)["loss"])
    else:
        assert out["distance_factor"] is None and plug.dse.distance is None
        assert torch.allclose(loss, dse_loss(out["dse"], labels, use_distance=False)["loss"])
    loss.backward()
    assert plug.mge.encoder.embed.linear.weight.grad is not None


def test_plugin_rejects_unknown_mode_and_size():
    with pytest.raises(ValueError, match="mode"):
        PointeNetPlugin(mode="dse")
    with pytest.raises(ValueError, match="size"):
        PointeNetPlugin(size="huge")


def toy_scene(n=2048, seed=0):
    """A LiDAR-like frame: ground, four car-sized boxes (foreground, their sides and tops), walls
    and poles (background that reaches the same heights). Returns xyz ``[1, n, 3]``, labels ``[1, n]``."""
    rng = np.random.default_rng(seed)
    ground_z = -1.7
    parts, labels = [], []

    def add(pts, lab):
        parts.append(pts)
        labels.append(np.full(len(pts), lab))

    n_box, n_wall, n_pole = 4 * 130, 3 * 110, 6 * 35
    n_ground = n - n_box - n_wall - n_pole
    add(np.c_[rng.uniform(2, 45, n_ground), rng.uniform(-20, 20, n_ground),
              ground_z + rng.normal(0, 0.03, n_ground)], 0)
    for cx, cy, yaw in ((10, -4, 0.2), (18, 5, -0.4), (27, -9, 1.2), (36, 3, 0.0)):
        m = 130
        u, v, face = rng.uniform(-1, 1, m), rng.uniform(0, 1, m), rng.integers(0, 3, m)
        lx = np.where(face == 0, u * 2.0, np.where(face == 1, np.sign(u) * 2.0, u * 2.0))
        ly = np.where(face == 0, np.sign(u) * 0.9, np.where(face == 1, rng.uniform(-0.9, 0.9, m),
                                                            rng.uniform(-0.9, 0.9, m)))
        lz = np.where(face == 2, 1.5, v * 1.5)
        c, s = np.cos(yaw), np.sin(yaw)
        add(np.c_[cx + c * lx - s * ly, cy + s * lx + c * ly, ground_z + lz], 1)
    for x0, y0, length, ang in ((8, 12, 14, 0.1), (30, -16, 12, -0.1), (40, 10, 8, 1.5)):
        t = rng.uniform(0, length, 110)
        add(np.c_[x0 + np.cos(ang) * t, y0 + np.sin(ang) * t, ground_z + rng.uniform(0, 3, 110)], 0)
    for px, py in ((6, -12), (14, 14), (22, 0), (30, 14), (34, -6), (42, -14)):
        a = rng.uniform(0, 2 * np.pi, 35)
        add(np.c_[px + 0.15 * np.cos(a), py + 0.15 * np.sin(a), ground_z + rng.uniform(0, 4, 35)], 0)
    xyz, lab = np.concatenate(parts), np.concatenate(labels)
    order = rng.permutation(n)
    return (torch.tensor(xyz[order], dtype=torch.float32).unsqueeze(0),
            torch.tensor(lab[order], dtype=torch.long).unsqueeze(0))


def test_plugin_overfits_toy_scene():
    torch.manual_seed(0)
    xyz, labels = toy_scene()
    fg_rate = labels.float().mean().item()
    assert 0.2 < fg_rate < 0.3
    plug = PointeNetPlugin(mode="mge_dse", size="slim", in_channels=3, mge=TINY, dse=dict(dims=(32, 32, 16)))
    opt = torch.optim.Adam(plug.parameters(), lr=0.01)
    for _ in range(150):
        loss = plug.loss(plug(xyz), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    plug.eval()
    with torch.no_grad():
        out = plug(xyz)
    pred = out["seg_logits"] > 0
    fg = labels == 1
    acc = (pred == fg).float().mean().item()
    recall_fg, recall_bg = pred[fg].float().mean().item(), (~pred[~fg]).float().mean().item()
    assert acc > 0.9 and recall_fg > 0.8 and recall_bg > 0.9, (acc, recall_fg, recall_bg)
