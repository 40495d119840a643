"""DSE with the distance factor learned from the task (``distance_target="learned"``) and the
control row that separates ``d`` from ``alpha``.

- eq. 8 sends a gradient into the distance branch through the normalised ``d~`` (autograd
  against central differences, float64), and none along the common scale of ``d``;
- on a seeded toy problem a raw ``d`` trained through eq. 8 collapses (to 0, or to the bins'
  floor), the normalised one does not;
- the existing modes' losses, at perturbed weights, equal eq. 8 / the focal loss written out;
- the presets differ from their rows only where their headers say, and the control preset's loss
  is the focal loss with ``alpha`` none and ``gamma = 2`` written out.
"""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pointenet.models import create_model, load_preset
from pointenet.models.scene import LEARNED_D_MIN, PointeNetPlugin
from pointenet.nn.dse import (DSE, DSEOutput, DistanceFactor, dse_loss, distance_focal_loss,
                              normalised_distance)

# A small scene encoder: 3 stages, 512 -> 128 -> 32 -> 8 centres for 512 points.
TINY = dict(num_points=512, embed_dim=12, k=8, reducers=(4, 4, 4), dim_expansion=(2, 2, 1), blocks=(1, 1, 1),
            surface_neighbours=(8, 8, None), decoder_dims=(48, 32, 32), decoder_blocks=(0, 1, 1))


def lidar_frame(n, batch=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(batch, n, 2, generator=g) * torch.tensor([70.0, 80.0]) - torch.tensor([0.0, 40.0])
    z = torch.randn(batch, n, 1, generator=g) * 0.5 - 1.0
    return torch.cat([xy, z, torch.rand(batch, n, 1, generator=g)], -1)


def labels_for(shape, seed=0, fg=0.3, ignored=0.05):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(shape, generator=g)
    lab = (u < fg).long()
    lab[u > 1 - ignored] = -1
    return lab


@torch.no_grad()
def perturb_(module, seed, scale=0.3):
    """Seeded noise on every parameter (weights away from their initial values)."""
    g = torch.Generator().manual_seed(seed)
    for p in module.parameters():
        p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return module


def literal_eq8(z, y, d, valid):
    """sum over valid points of -d (1 - p_t)^(1/d) log p_t / N_fg, in numpy float64."""
    z, y, d, valid = (np.asarray(a, dtype=np.float64) for a in (z, y, d, valid))
    p = 1 / (1 + np.exp(-z))
    pt = np.where(y == 1, p, 1 - p)
    per = -d * (1 - pt) ** (1 / d) * np.log(pt)
    return (per * valid).sum() / max((y * valid).sum(), 1)


def literal_focal(z, y, gamma, alpha, valid):
    """sum over valid points of -alpha_t (1 - p_t)^gamma log p_t / N_fg (alpha None: 1)."""
    z, y, valid = (np.asarray(a, dtype=np.float64) for a in (z, y, valid))
    p = 1 / (1 + np.exp(-z))
    pt = np.where(y == 1, p, 1 - p)
    at = 1.0 if alpha is None else np.where(y == 1, alpha, 1 - alpha)
    per = -at * (1 - pt) ** gamma * np.log(pt)
    return (per * valid).sum() / max((y * valid).sum(), 1)


def literal_range_ce(xyz, bin_logits, d_min, max_range, bins):
    """Mean cross-entropy of the bins to the two-hot target around the range value, numpy."""
    xyz, bin_logits = np.asarray(xyz, np.float64), np.asarray(bin_logits, np.float64)
    r = np.hypot(xyz[..., 0], xyz[..., 1])
    tau = d_min + (1 - d_min) * np.minimum(r / max_range, 1)
    u = (tau - d_min) / (1 - d_min) * (bins - 1)
    lo = np.clip(np.floor(u), 0, bins - 2).astype(int)
    w = np.clip(u - lo, 0, 1)
    target = np.zeros(bin_logits.shape)
    np.put_along_axis(target, lo[..., None], (1 - w)[..., None], -1)
    hi = np.take_along_axis(target, lo[..., None] + 1, -1) + w[..., None]
    np.put_along_axis(target, lo[..., None] + 1, hi, -1)
    m = bin_logits.max(-1, keepdims=True)
    log_sm = bin_logits - m - np.log(np.exp(bin_logits - m).sum(-1, keepdims=True))
    return -(target * log_sm).sum(-1).mean()


# ------------------------------------------------------------- (1) d gets eq. 8's gradient ----

def _learned_seg(dse, feat, xyz, labels):
    return dse_loss(dse(feat, xyz), labels, distance_target="learned", distance_mean=dse.distance.d_min)


def test_learned_d_gets_the_gradient_of_eq8_finite_differences():
    torch.manual_seed(0)
    dse = perturb_(DSE(6, dims=(8, 8, 8), distance_hidden=5, bins=4, d_min=0.5), seed=1).double()
    feat = torch.randn(2, 40, 6, dtype=torch.float64)
    xyz = lidar_frame(40, batch=2, seed=2)[..., :3].double()
    labels = labels_for((2, 40), seed=3)
    terms = _learned_seg(dse, feat, xyz, labels)
    assert terms["distance_loss"] == 0 and torch.equal(terms["loss"], terms["seg_loss"])
    params = list(dse.distance.parameters())
    grads = torch.autograd.grad(terms["loss"], params)
    assert sum(g.abs().sum() for g in grads) > 1e-4  # a real gradient, not a zero one
    h = 1e-6
    for p, g in zip(params, grads):
        fd = torch.zeros_like(p)
        with torch.no_grad():
            for i in range(p.numel()):
                flat = p.view(-1)
                old = flat[i].item()
                flat[i] = old + h
                up = _learned_seg(dse, feat, xyz, labels)["loss"]
                flat[i] = old - h
                down = _learned_seg(dse, feat, xyz, labels)["loss"]
                flat[i] = old
                fd.view(-1)[i] = (up - down) / (2 * h)
        assert torch.allclose(g, fd, rtol=1e-5, atol=1e-9), (g, fd)
    # contrast: the range target's eq. 8 term sends nothing into the branch
    seg = dse_loss(dse(feat, xyz), labels)["seg_loss"]
    assert all(g is None for g in torch.autograd.grad(seg, params, allow_unused=True))


def test_normalisation_removes_the_collapse_direction():
    """sum_k d_k dL/dd_k = 0 through the normalised d~ (no gradient along d -> c d), while the raw
    d's gradient of eq. 8 is positive for every point (eq. 8 only falls as d falls)."""
    g = torch.Generator().manual_seed(0)
    z = torch.randn(300, generator=g, dtype=torch.float64) * 3
    y = (torch.rand(300, generator=g) < 0.3).double()
    valid = torch.rand(300, generator=g) < 0.9
    d = (0.5 + 0.5 * torch.rand(300, generator=g, dtype=torch.float64)).requires_grad_()
    per = distance_focal_loss(z, y, normalised_distance(d, 0.5, valid), reduction="none")
    (gd,) = torch.autograd.grad((per * valid).sum(), d)
    assert abs((gd * d).sum().item()) < 1e-12 * gd.abs().sum().item()
    assert (gd > 0).any() and (gd < 0).any()  # it moves d between points
    assert (gd[~valid] == 0).all()  # ignored points are outside the loss and the mean <d>
    with torch.no_grad():
        dn = normalised_distance(d, 0.5, valid)
    assert torch.allclose(dn[valid].mean(), torch.tensor(0.5, dtype=torch.float64))
    assert torch.allclose(normalised_distance(3 * d, 0.5, valid), dn)  # scale invariant
    d_raw = d.detach().clone().requires_grad_()
    (g_raw,) = torch.autograd.grad(distance_focal_loss(z, y, d_raw, reduction="sum"), d_raw)
    a, b = -F.logsigmoid(z * (2 * y - 1)), -F.logsigmoid(-z * (2 * y - 1))
    dd = d_raw.detach()
    assert torch.allclose(g_raw, a * torch.exp(-b / dd) * (1 + b / dd))  # the closed form
    assert (g_raw > 0).all()


# ----------------------------------------------------------------- (2) no collapse (toy) ----

def _toy(n=1024):
    """Fixed logits whose true-class logit falls with range: near points easy, far points hard."""
    g = torch.Generator().manual_seed(0)
    xy = torch.rand(1, n, 2, generator=g) * torch.tensor([70.0, 80.0]) - torch.tensor([0.0, 40.0])
    xyz = torch.cat([xy, torch.zeros(1, n, 1)], -1)
    r = xy.norm(dim=-1)
    labels = (torch.rand(1, n, generator=g) < 0.3).long()
    z_true = 3.0 - 5.0 * (r / 70).clamp(max=1.2)
    return xyz, labels, z_true * (2 * labels - 1), r


def _train_branch(d_min, learned, steps=200, lr=0.05):
    xyz, labels, logits, r = _toy()
    torch.manual_seed(1)
    branch = DistanceFactor(hidden=16, bins=8, d_min=d_min)
    opt = torch.optim.Adam(branch.parameters(), lr=lr)
    const = None

    def loss_of(d, bin_logits):
        out = DSEOutput(features=logits[..., None], logits=logits, prob=logits.sigmoid(), distance_factor=d,
                        distance_logits=bin_logits, distance_target=branch.target(xyz))
        if learned:
            return dse_loss(out, labels, distance_target="learned", distance_mean=d_min)["loss"]
        # the unregularised variant: eq. 8 with the raw d, not detached
        return distance_focal_loss(logits, labels, d, reduction="sum") / labels.sum()

    for step in range(steps):
        loss = loss_of(*branch(xyz))
        if step == 0:
            const = loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        d, bin_logits = branch(xyz)
        final = loss_of(d, bin_logits).item()
    return d[0], r[0], const, final


def test_raw_d_trained_through_eq8_collapses():
    d, _, first, last = _train_branch(d_min=0.0, learned=False)
    assert d.mean() < 0.01 and last < 0.05 * first  # d -> 0 and the loss with it
    d, _, _, _ = _train_branch(d_min=0.5, learned=False)
    assert (d - 0.5).abs().max() < 5e-3  # every point at the bins' floor: no distance left in d


def test_normalised_d_trained_through_eq8_does_not_collapse():
    d_min = LEARNED_D_MIN
    d, r, first, last = _train_branch(d_min=d_min, learned=True)
    dn = normalised_distance(d, d_min)
    assert abs(dn.mean().item() - d_min) < 1e-6
    assert dn.min() >= d_min ** 2 - 1e-6 and dn.max() <= 1 + 1e-6  # d~ in [d_min^2, 1]
    assert 0.6 < d.mean() < 0.95  # the raw d stays off the floor it collapses to unregularised
    assert dn.std() > 0.1  # not a constant: d depends on where the point is
    # shaped by the task: easy (near) points get the larger d~, as the gradient analysis says
    near, far = r < 15, r > 55
    assert dn[near].mean() > 1.5 * dn[far].mean()
    assert last < 0.8 * first


# -------------------------------------------------------- (3) existing modes are unchanged ----

@pytest.mark.parametrize("mode", ["mge_dse", "mge_dse_nod"])
def test_existing_modes_equal_the_written_out_losses(mode):
    torch.manual_seed(0)
    plug = perturb_(PointeNetPlugin(mode=mode, size="slim", in_channels=4, mge=TINY), seed=4)
    assert plug.distance_target == "range"
    x = lidar_frame(512, batch=2, seed=5)
    labels = labels_for((2, 512), seed=6)
    out = plug(x)
    loss = plug.loss(out, labels)
    z, y, valid = out["seg_logits"].detach(), labels.clamp(min=0), labels >= 0
    if mode == "mge_dse":
        dse = plug.dse.distance
        assert dse.d_min == 0.25  # the range target keeps its floor
        d = out["distance_factor"].detach()
        want = literal_eq8(z, y, d, valid) + literal_range_ce(x[..., :3], out["dse"].distance_logits.detach(),
                                                               dse.d_min, dse.max_range, dse.bins)
        # eq. 8's term sends nothing into the distance branch, the cross-entropy does
        seg = plug.loss_terms(out, labels)["seg_loss"]
        grads = torch.autograd.grad(seg, list(dse.parameters()), retain_graph=True, allow_unused=True)
        assert all(g is None for g in grads)
    else:
        assert plug.dse.distance is None
        want = literal_focal(z, y, 2.0, 0.25, valid)
    assert math.isclose(loss.item(), want, rel_tol=1e-5), (loss.item(), want)
    explicit = dse_loss(out["dse"], labels, use_distance=mode == "mge_dse", distance_target="range")["loss"]
    assert torch.equal(loss, explicit)


def test_learned_plugin_loss_equals_eq8_on_the_normalised_d():
    torch.manual_seed(0)
    plug = perturb_(PointeNetPlugin(mode="mge_dse", size="slim", in_channels=4, mge=TINY,
                                    distance_target="learned"), seed=7)
    assert plug.dse.distance.d_min == LEARNED_D_MIN
    x = lidar_frame(512, batch=2, seed=8)
    labels = labels_for((2, 512), seed=9)
    out = plug(x)
    loss = plug.loss(out, labels)
    valid = (labels >= 0).numpy()
    d = out["distance_factor"].detach().numpy().astype(np.float64)
    dn = LEARNED_D_MIN * d / d[valid].mean()
    want = literal_eq8(out["seg_logits"].detach(), labels.clamp(min=0), dn, valid)
    assert math.isclose(loss.item(), want, rel_tol=1e-5), (loss.item(), want)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in plug.dse.distance.parameters())


def test_learned_target_is_rejected_where_it_cannot_apply():
    with pytest.raises(ValueError, match="mge_dse"):
        PointeNetPlugin(mode="mge_dse_nod", size="slim", mge=TINY, distance_target="learned")
    with pytest.raises(ValueError, match="distance_target"):
        PointeNetPlugin(mode="mge_dse", size="slim", mge=TINY, distance_target="fitted")
    with pytest.raises(ValueError, match="d_min"):
        PointeNetPlugin(mode="mge_dse", size="slim", mge=TINY, dse=dict(d_min=0.0), distance_target="learned")
    out = DSE(4, dims=(4, 4, 4))(torch.randn(1, 8, 4), lidar_frame(8)[..., :3])
    with pytest.raises(ValueError, match="distance_mean"):
        dse_loss(out, torch.zeros(1, 8), distance_target="learned")
    with pytest.raises(ValueError, match="positive"):
        normalised_distance(out.distance_factor, 0.0)


# ------------------------------------------------------------------------ (4) the presets ----

def _model_without(preset, *keys):
    return {k: v for k, v in load_preset(preset)["model"].items() if k not in keys}


def test_presets_differ_from_their_rows_only_in_the_plugin():
    for name in ("det-sim-mge-dse-learned", "det-sim-mge-dse-nod-noalpha"):
        raw, base = load_preset(name), load_preset("det-sim-mge-dse")
        assert {k: v for k, v in raw.items() if k != "model"} == {k: v for k, v in base.items() if k != "model"}
    learned = load_preset("det-sim-mge-dse-learned")["model"]
    assert learned["plugin_args"] == {"distance_target": "learned"}
    assert _model_without("det-sim-mge-dse-learned", "plugin_args") == _model_without("det-sim-mge-dse")
    control = load_preset("det-sim-mge-dse-nod-noalpha")["model"]
    assert control["plugin_args"] == {"alpha": None}
    assert _model_without("det-sim-mge-dse-nod-noalpha", "plugin_args") == _model_without("det-sim-mge-dse-nod")
    assert (_model_without("det-sim-mge-dse-nod-noalpha", "plugin_args", "plugin")
            == _model_without("det-sim-mge-dse", "plugin"))


def test_preset_parameter_counts():
    def count(name):
        return sum(p.numel() for p in create_model(preset=name).parameters() if p.requires_grad)

    assert count("det-sim-mge-dse-learned") == count("det-sim-mge-dse") == 573_756
    assert count("det-sim-mge-dse-nod-noalpha") == count("det-sim-mge-dse-nod") == 573_396


def test_control_preset_loss_is_the_focal_loss_without_alpha():
    torch.manual_seed(0)
    plug = perturb_(create_model(preset="det-sim-mge-dse-nod-noalpha").plugin, seed=10)
    assert plug.mode == "mge_dse_nod" and plug.loss_kwargs["alpha"] is None
    assert plug.loss_kwargs["gamma"] == 2.0
    x = lidar_frame(1024, batch=1, seed=11)
    labels = labels_for((1, 1024), seed=12)
    out = plug(x)
    z, y, valid = out["seg_logits"].detach(), labels.clamp(min=0), labels >= 0
    assert z.std() > 0.1  # perturbed weights: logits of both signs, not the prior
    loss = plug.loss(out, labels).item()
    want = literal_focal(z, y, 2.0, None, valid)
    assert math.isclose(loss, want, rel_tol=1e-5), (loss, want)
    # ... which is 2 x eq. 8 at the constant d = 1/2
    assert math.isclose(want, 2 * literal_eq8(z, y, np.full(z.shape, 0.5), valid), rel_tol=1e-9)
    # and not the alpha = 0.25 row's loss
    nod = create_model(preset="det-sim-mge-dse-nod").plugin
    assert nod.loss_kwargs["alpha"] == 0.25
    assert not math.isclose(loss, literal_focal(z, y, 2.0, 0.25, valid), rel_tol=1e-2)


def test_control_preset_loss_at_random_logits():
    plug = create_model(preset="det-sim-mge-dse-nod-noalpha").plugin
    g = torch.Generator().manual_seed(13)
    z = torch.randn(2, 300, generator=g) * 4
    labels = labels_for((2, 300), seed=14)
    out = {"dse": DSEOutput(features=z[..., None], logits=z, prob=z.sigmoid()), "features": z[..., None]}
    got = plug.loss(out, labels).item()
    want = literal_focal(z, labels.clamp(min=0), 2.0, None, labels >= 0)
    assert math.isclose(got, want, rel_tol=1e-5), (got, want)
