"""Literal reference PointeNet, written straight from the paper's equations in the ``[B, C, G, K]``
layout of the authors' code (1x1 convolutions, batch norm, explicit concatenation with repeated
centre features, PosE permuted to channels-first): the shape classifier and the part segmenter
(PointNet++-style feature propagation, global context, category token). It is the numerical oracle
of the fast models in ``pointenet.models`` and the baseline of ``pointenet bench``.

Weights come from a fast model (:func:`reference_from`), so both compute with the same numbers;
:func:`tensor_pairs` lists which tensor of the reference holds which of the fast model's, for
comparing gradients too, and :func:`perturb_` moves every parameter and buffer of a fast model
away from its initial value, so that a comparison covers every one of them. Every step follows
the input's dtype, so a float64 copy of the reference is a float64 oracle.
"""

from __future__ import annotations

import torch
from torch import nn

from pointenet.ops.knn import break_ties  # topk leaves exact ties unspecified: ties by index, as the fast models


# ---------------------------------------------------------- non-learnable steps (eqs. 1, 4-6)
def square_distance(src, dst):
    """[B, M, 3], [B, N, 3] -> [B, M, N] squared distances by the expansion |a|^2 + |b|^2 - 2ab."""
    d = -2 * torch.matmul(src, dst.permute(0, 2, 1))
    d += torch.sum(src ** 2, -1).unsqueeze(-1)
    d += torch.sum(dst ** 2, -1).unsqueeze(1)
    return d


def index_points(points, idx):
    """[B, N, C] by [B, ...] -> [B, ..., C] with an explicit batch index (as the release does)."""
    B = points.shape[0]
    batch = torch.arange(B, device=points.device).view(B, *[1] * (idx.dim() - 1)).expand_as(idx)
    return points[batch, idx, :]


def fps(xyz, n):
    """Farthest point sampling from index 0, a torch loop (the release's CUDA kernel swapped out)."""
    B, N, _ = xyz.shape
    idx = torch.zeros(B, n, dtype=torch.long)
    dist = torch.full((B, N), 1e10)
    far = torch.zeros(B, dtype=torch.long)
    rows = torch.arange(B)
    for i in range(n):
        idx[:, i] = far
        c = xyz[rows, far, :].view(B, 1, 3)
        dist = torch.min(dist, torch.sum((xyz - c) ** 2, -1))
        far = torch.max(dist, -1)[1]
    return idx


def local_geometry(knn_xyz):
    """Eqs. 5-6 on [B, G, S, 3]: covariance, smallest eigenvector (sign: largest component > 0),
    eigenvalues (descending, + 1e-9) normalised to sum 1."""
    p = knn_xyz.double()
    mean = p.mean(2, keepdim=True)
    cov = torch.matmul(p.transpose(2, 3), p) / p.shape[2] - torch.matmul(mean.transpose(2, 3), mean)
    cov = (cov + cov.transpose(2, 3)) / 2
    evals, evecs = torch.linalg.eigh(cov)
    n = evecs[..., 0]
    sign = torch.where(n.gather(-1, n.abs().argmax(-1, keepdim=True)) < 0, -1.0, 1.0)
    lam = evals.flip(-1).clamp_min(0) + 1e-9
    return (n * sign).to(knn_xyz.dtype), (lam / lam.sum(-1, keepdim=True)).to(knn_xyz.dtype)


def pose_geo(knn_xyz, out_dim, alpha, beta):
    """PosE of [B, 3, G, K] offsets -> [B, out_dim, G, K] (channels-first, as released)."""
    B, _, G, K = knn_xyz.shape
    F = out_dim // 6
    dim_embed = torch.pow(alpha, torch.arange(F, dtype=knn_xyz.dtype) / F)
    div = torch.div(beta * knn_xyz.unsqueeze(-1), dim_embed)
    pe = torch.cat([torch.sin(div), torch.cos(div)], -1)
    return pe.permute(0, 1, 4, 2, 3).contiguous().view(B, out_dim, G, K)


# ------------------------------------------------------- learnable layers, [B, C, ...] layout
def conv_bn(cin, cout, dims, bias=False, act=True):
    conv = (nn.Conv1d if dims == 1 else nn.Conv2d)(cin, cout, 1, bias=bias)
    bn = nn.BatchNorm1d(cout) if dims == 1 else nn.BatchNorm2d(cout)
    return nn.Sequential(conv, bn, nn.ReLU(inplace=True)) if act else nn.Sequential(conv, bn)


class Res(nn.Module):
    def __init__(self, c, hidden, dims, bias=True):
        super().__init__()
        self.net1 = conv_bn(c, hidden, dims, bias)
        self.net2 = conv_bn(hidden, c, dims, bias, act=False)

    def forward(self, x):
        return torch.relu_(self.net2(self.net1(x)) + x)  # in place on the sum, as released


class RefMLGA(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg.out_dim
        self.cfg = cfg
        self.linear1 = conv_bn(2 * cfg.in_dim, d, 1)
        self.linear2 = nn.Sequential(*[Res(d, d // 2, 2) for _ in range(cfg.blocks)])
        self.surface = cfg.surface_neighbours is not None
        if self.surface:
            self.norm_embedding = conv_bn(3, d, 1)
            self.curv_embedding = conv_bn(3, d, 1)
            self.alpha = nn.Parameter(torch.ones(3, d))
            self.beta = nn.Parameter(torch.zeros(3, d))
            tail = {"linear": lambda: conv_bn(d, d, 1), "residual": lambda: Res(d, d, 1, bias=False),
                    "none": nn.Identity}[cfg.maa_tail]
            self.tail = tail()

    def forward(self, lc_xyz, lc_x, knn_xyz, knn_x):
        cfg = self.cfg
        B, G, K, C = knn_x.shape
        if self.surface:
            n, c = local_geometry(knn_xyz[:, :, :cfg.surface_neighbours])
            fn = self.norm_embedding(n.permute(0, 2, 1))
            fc = self.curv_embedding(c.permute(0, 2, 1))
        rel = knn_xyz - lc_xyz.unsqueeze(-2)
        std = torch.std(rel.reshape(B, -1), dim=-1).view(B, 1, 1, 1)
        rel = rel / (std + 1e-5)
        knn_x = torch.cat([knn_x, lc_x.reshape(B, G, 1, -1).repeat(1, 1, K, 1)], dim=-1)
        knn_x = self.linear1(knn_x.permute(0, 3, 1, 2).reshape(B, -1, G * K)).reshape(B, -1, G, K)
        pe = pose_geo(rel.permute(0, 3, 1, 2), cfg.out_dim, cfg.alpha, cfg.beta)
        x = knn_x + pe
        x *= pe  # in place, as released
        x = self.linear2(x)
        x = x.max(-1)[0] + x.mean(-1)  # [B, D, G]
        if self.surface:
            x = sum(self.alpha[i].view(1, -1, 1) * f + self.beta[i].view(1, -1, 1)
                    for i, f in enumerate([x, fn, fc]))
            x = self.tail(x)
        return x


class RefMGE(nn.Module):
    def __init__(self, fast_encoder):
        super().__init__()
        self.k, self.reducers = fast_encoder.k, fast_encoder.reducers
        cin, d0 = fast_encoder.embed.linear.in_features, fast_encoder.dims[0]
        self.raw_point_embed = conv_bn(cin, d0, 1)
        self.stages = nn.ModuleList(RefMLGA(s.cfg) for s in fast_encoder.stages)

    def forward(self, xyz, x):
        """xyz [B, N, 3], x [B, C, N] -> lists of xyz [B, N_i, 3] and features [B, D_i, N_i]."""
        x = self.raw_point_embed(x)
        xyzs, feats = [xyz], [x]
        for r, stage in zip(self.reducers, self.stages):
            xt = x.permute(0, 2, 1)
            idx = fps(xyz, xyz.shape[1] // r)
            lc_xyz, lc_x = index_points(xyz, idx), index_points(xt, idx)
            dist = square_distance(lc_xyz, xyz)
            knn = torch.topk(dist, min(self.k + 1, dist.shape[-1]), dim=-1, largest=False, sorted=True)
            knn_idx = break_ties(dist, *knn, self.k)[1]
            x = stage(lc_xyz, lc_x, index_points(xyz, knn_idx), index_points(xt, knn_idx))
            xyz = lc_xyz
            xyzs.append(xyz)
            feats.append(x)
        return xyzs, feats


class RefCls(nn.Module):
    def __init__(self, fast):
        super().__init__()
        self.features_kind = fast.input_features
        self.mge = RefMGE(fast.encoder)
        layers = []
        for m in fast.head:
            if isinstance(m, nn.Linear):
                layers.append(nn.Linear(m.in_features, m.out_features))
            elif isinstance(m, nn.Dropout):
                layers.append(nn.Dropout(m.p))
            else:
                layers += [nn.Linear(m.linear.in_features, m.linear.out_features), nn.BatchNorm1d(m.linear.out_features),
                           nn.ReLU(inplace=True)]
        self.classifier = nn.Sequential(*layers)

    def forward(self, points):
        from pointenet.models.inputs import input_features

        xyz = points[..., :3].contiguous()
        _, feats = self.mge(xyz, input_features(points, self.features_kind).permute(0, 2, 1))
        x = feats[-1]
        return self.classifier(x.max(-1)[0] + x.mean(-1))


def three_interpolate(xyz, src_xyz, src_x, eps=1e-8):
    """[B, N, 3], [B, S, 3], [B, C, S] -> [B, C, N]: inverse squared-distance weights over the 3
    nearest sparse points (all of them when S < 3), normalised to sum 1."""
    B, N, _ = xyz.shape
    S = src_xyz.shape[1]
    if S == 1:
        return src_x.repeat(1, 1, N)
    d, idx = square_distance(xyz, src_xyz).clamp_min(0).sort(dim=-1, stable=True)
    d, idx = d[:, :, :3], idx[:, :, :3]
    w = 1.0 / (d + eps)
    w = w / torch.sum(w, dim=2, keepdim=True)
    up = torch.sum(index_points(src_x.permute(0, 2, 1), idx) * w.view(B, N, -1, 1), dim=2)
    return up.permute(0, 2, 1)


class RefFP(nn.Module):
    def __init__(self, fast_fp):
        super().__init__()
        lin = fast_fp.fuse.linear
        self.fuse = conv_bn(lin.in_features, lin.out_features, 1, bias=True)
        self.refine = nn.Sequential(*[Res(lin.out_features, lin.out_features, 1) for _ in fast_fp.refine])

    def forward(self, xyz, skip, src_xyz, src_x):
        up = three_interpolate(xyz, src_xyz, src_x)
        return self.refine(self.fuse(torch.cat([skip, up], dim=1)))


class RefPartSeg(nn.Module):
    def __init__(self, fast):
        super().__init__()
        self.features_kind, self.num_categories = fast.input_features, fast.num_categories
        self.mge = RefMGE(fast.encoder)
        self.decoder = nn.ModuleList(RefFP(fp) for fp in fast.decoder)
        self.global_maps = nn.ModuleList(conv_bn(m.linear.in_features, m.linear.out_features, 1, bias=True)
                                         for m in fast.global_maps)
        g = fast.global_fuse.linear
        self.global_fuse = conv_bn(g.in_features, g.out_features, 1, bias=True)
        self.category_map = nn.Sequential(*[conv_bn(m.linear.in_features, m.linear.out_features, 1, bias=True)
                                            for m in fast.category_map])
        h, out = fast.head[0].linear, fast.head[2]
        self.classifier = nn.Sequential(conv_bn(h.in_features, h.out_features, 1, bias=True, act=False),
                                        nn.Dropout(fast.head[1].p), nn.Conv1d(out.in_features, out.out_features, 1))

    def forward(self, points, category):
        from pointenet.models.inputs import input_features

        xyz = points[..., :3].contiguous()
        xyzs, feats = self.mge(xyz, input_features(points, self.features_kind).permute(0, 2, 1))
        xyzs, feats = xyzs[::-1], feats[::-1]  # deepest first
        x = feats[0]
        for i, fp in enumerate(self.decoder):
            x = fp(xyzs[i + 1], feats[i + 1], xyzs[i], x)
        context = torch.cat([m(f).max(-1, keepdim=True)[0] for m, f in zip(self.global_maps, feats)], dim=1)
        context = self.global_fuse(context)
        one_hot = nn.functional.one_hot(category.long(), self.num_categories).to(x.dtype).unsqueeze(-1)
        token = self.category_map(one_hot)
        N = x.shape[-1]
        x = torch.cat([x, context.repeat(1, 1, N), token.repeat(1, 1, N)], dim=1)
        return self.classifier(x).permute(0, 2, 1)


# ---------------------------------------------------------------- weights from the fast model
Pairs = list[tuple[torch.Tensor, torch.Tensor]]


def _bn_pairs(ref_bn, fast_bn) -> Pairs:
    return [(getattr(fast_bn, n), getattr(ref_bn, n))
            for n in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]


def _linear_pairs(ref_lin, fast_lin) -> Pairs:
    pairs = [(fast_lin.weight, ref_lin.weight)]
    return pairs + ([(fast_lin.bias, ref_lin.bias)] if ref_lin.bias is not None else [])


def _pairs(conv_bn_pair, fast_linear_bn) -> Pairs:
    return _linear_pairs(conv_bn_pair[0], fast_linear_bn.linear) + _bn_pairs(conv_bn_pair[1], fast_linear_bn.bn)


def _res_pairs(ref_res, fast_res) -> Pairs:
    return _pairs(ref_res.net1, fast_res.inner) + _pairs(ref_res.net2, fast_res.outer)


def tensor_pairs(ref: nn.Module, fast: nn.Module) -> Pairs:
    """``(fast tensor, reference tensor)`` for every parameter and buffer of ``fast`` that the
    reference ``ref`` (built by :func:`reference_from`) holds; the reference's convolution
    weights are the fast linears' weights with a trailing 1 (``view_as`` maps one to the other).
    Tensors of ``fast`` not listed have no counterpart (the idle branches of ``keep_unused``)."""
    pairs = _mge_pairs(ref.mge, fast.encoder)
    return pairs + (_partseg_pairs(ref, fast) if isinstance(ref, RefPartSeg) else _cls_head_pairs(ref, fast))


def reference_from(fast: nn.Module) -> nn.Module:
    """A literal reference model holding exactly the weights (and BN statistics) of ``fast``: a
    ``pointenet-cls`` or ``pointenet-partseg`` with all three geometry branches and MAA."""
    from pointenet.models.pointenet import PointeNetPartSeg

    for fs in fast.encoder.stages:
        if list(fs.cfg.branches) != ["spatial", "normal", "curvature"] or fs.cfg.aggregation != "maa":
            raise ValueError("the reference implements the full model (three branches, MAA) only")
    ref = RefPartSeg(fast) if isinstance(fast, PointeNetPartSeg) else RefCls(fast)
    with torch.no_grad():
        for f, r in tensor_pairs(ref, fast):
            r.copy_(f.view_as(r))
    return ref.train(fast.training)


def _partseg_pairs(ref, fast) -> Pairs:
    pairs = []
    for rf, ff in zip(ref.decoder, fast.decoder):
        pairs += _pairs(rf.fuse, ff.fuse)
        for rb, fb in zip(rf.refine, ff.refine):
            pairs += _res_pairs(rb, fb)
    for rm, fm in zip(ref.global_maps, fast.global_maps):
        pairs += _pairs(rm, fm)
    pairs += _pairs(ref.global_fuse, fast.global_fuse)
    for rm, fm in zip(ref.category_map, fast.category_map):
        pairs += _pairs(rm, fm)
    return pairs + _pairs(ref.classifier[0], fast.head[0]) + _linear_pairs(ref.classifier[2], fast.head[2])


def _mge_pairs(ref_mge, encoder) -> Pairs:
    pairs = _pairs(ref_mge.raw_point_embed, encoder.embed)
    for fs, rs in zip(encoder.stages, ref_mge.stages):
        pairs += _pairs(rs.linear1, fs.spatial.linear)
        for rb, fb in zip(rs.linear2, fs.blocks):
            pairs += _res_pairs(rb, fb)
        if rs.surface:
            pairs += _pairs(rs.norm_embedding, fs.embed["normal"].embed)
            pairs += _pairs(rs.curv_embedding, fs.embed["curvature"].embed)
            # MAA's parameters by attribute, wherever the module keeps them
            pairs += [(fs.aggregate.alpha, rs.alpha), (fs.aggregate.beta, rs.beta)]
            if fs.cfg.maa_tail == "linear":
                pairs += _pairs(rs.tail, fs.aggregate.tail)
            elif fs.cfg.maa_tail == "residual":
                pairs += _res_pairs(rs.tail, fs.aggregate.tail)
    return pairs


def _cls_head_pairs(ref, fast) -> Pairs:
    heads = [m for m in fast.head if not isinstance(m, nn.Dropout)]
    r_lin = [m for m in ref.classifier if isinstance(m, nn.Linear)]
    r_bn = [m for m in ref.classifier if isinstance(m, nn.BatchNorm1d)]
    pairs = []
    for i, m in enumerate(heads):
        pairs += _linear_pairs(r_lin[i], m if isinstance(m, nn.Linear) else m.linear)
        if not isinstance(m, nn.Linear):
            pairs += _bn_pairs(r_bn[i], m.bn)
    return pairs


# ------------------------------------------------------------------------ trained-like values
def perturb_(model: nn.Module, seed: int = 0) -> nn.Module:
    """Every parameter and batch-norm statistic of the fast model ``model`` moved away from its
    initial value, in place, from a generator seeded with ``seed``; returns ``model``.

    At initial values some terms vanish (MAA's ``alpha = 1``, ``beta = 0`` make eq. 7 a plain
    sum; batch norm's ``gamma = 1``, ``beta = 0``), so a comparison there cannot tell which
    branch or affine a parameter belongs to. Here: MAA ``alpha ~ U(0.5, 1.5)``, ``beta ~
    N(0, 0.5^2)``; batch-norm ``gamma ~ U(0.5, 1.5)``, ``beta ~ N(0, 0.5^2)``, running variance
    times ``U(0.5, 2)`` and running mean shifted by ``N(0, 0.5^2)`` running standard deviations
    (so that calibrated statistics stay of the activations' scale); every other parameter times
    ``U(0.75, 1.25)`` elementwise. (``num_batches_tracked`` counts updates and changes nothing
    the model computes with its fixed momentum.)
    """
    from pointenet.nn.maa import MAA

    g = torch.Generator().manual_seed(seed)

    def uniform(t, lo, hi):
        return (torch.rand(t.shape, generator=g, dtype=torch.float64) * (hi - lo) + lo).to(t)

    def normal(t, std):
        return (torch.randn(t.shape, generator=g, dtype=torch.float64) * std).to(t)
    done = set()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, MAA):
                m.alpha.copy_(uniform(m.alpha, 0.5, 1.5))
                m.beta.copy_(normal(m.beta, 0.5))
                done |= {id(m.alpha), id(m.beta)}
            elif isinstance(m, nn.modules.batchnorm._BatchNorm):
                m.weight.copy_(uniform(m.weight, 0.5, 1.5))
                m.bias.copy_(normal(m.bias, 0.5))
                m.running_var.mul_(uniform(m.running_var, 0.5, 2.0))
                m.running_mean.add_(normal(m.running_mean, 0.5) * m.running_var.sqrt())
                done |= {id(m.weight), id(m.bias)}
        for p in model.parameters():
            if id(p) not in done:
                p.mul_(uniform(p, 0.75, 1.25))
    return model
