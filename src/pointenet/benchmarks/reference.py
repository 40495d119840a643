"""Literal reference PointeNet, written straight from the paper's equations in the ``[B, C, G, K]``
layout of the authors' code (1x1 convolutions, batch norm, explicit concatenation with repeated
centre features, PosE permuted to channels-first): the shape classifier and the part segmenter
(PointNet++-style feature propagation, global context, category token). It is the numerical oracle
of the fast models in ``pointenet.models`` and the baseline of ``pointenet bench``.

Weights come from a fast model (:func:`reference_from`), so both compute with the same numbers.
"""

from __future__ import annotations

import torch
from torch import nn

from pointenet.ops.knn import break_ties  # topk leaves exact ties unspecified: ties by index, as the fast models


# ---------------------------------------------------------------- non-learnable steps (eqs. 1, 4-6)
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
    return (n * sign).float(), (lam / lam.sum(-1, keepdim=True)).float()


def pose_geo(knn_xyz, out_dim, alpha, beta):
    """PosE of [B, 3, G, K] offsets -> [B, out_dim, G, K] (channels-first, as released)."""
    B, _, G, K = knn_xyz.shape
    F = out_dim // 6
    dim_embed = torch.pow(alpha, torch.arange(F).float() / F)
    div = torch.div(beta * knn_xyz.unsqueeze(-1), dim_embed)
    pe = torch.cat([torch.sin(div), torch.cos(div)], -1)
    return pe.permute(0, 1, 4, 2, 3).contiguous().view(B, out_dim, G, K)


# ---------------------------------------------------------------- learnable layers, [B, C, ...] layout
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
        one_hot = nn.functional.one_hot(category.long(), self.num_categories).float().unsqueeze(-1)
        token = self.category_map(one_hot)
        N = x.shape[-1]
        x = torch.cat([x, context.repeat(1, 1, N), token.repeat(1, 1, N)], dim=1)
        return self.classifier(x).permute(0, 2, 1)


# ---------------------------------------------------------------- weights from the fast model
def _copy(conv_bn_pair, fast_linear_bn):
    conv, bn = conv_bn_pair[0], conv_bn_pair[1]
    conv.weight.copy_(fast_linear_bn.linear.weight.view_as(conv.weight))
    if conv.bias is not None:
        conv.bias.copy_(fast_linear_bn.linear.bias)
    bn.load_state_dict(fast_linear_bn.bn.state_dict())


def _copy_res(ref_res, fast_res):
    _copy(ref_res.net1, fast_res.inner)
    _copy(ref_res.net2, fast_res.outer)


def reference_from(fast: nn.Module) -> nn.Module:
    """A literal reference model holding exactly the weights (and BN statistics) of ``fast``: a
    ``pointenet-cls`` or ``pointenet-partseg`` with all three geometry branches and MAA."""
    from pointenet.models.pointenet import PointeNetPartSeg

    ref = RefPartSeg(fast) if isinstance(fast, PointeNetPartSeg) else RefCls(fast)
    with torch.no_grad():
        _copy_mge(ref.mge, fast.encoder)
        if isinstance(ref, RefPartSeg):
            _copy_partseg(ref, fast)
        else:
            _copy_cls_head(ref, fast)
    return ref.train(fast.training)


def _copy_partseg(ref, fast):
    for rf, ff in zip(ref.decoder, fast.decoder):
        _copy(rf.fuse, ff.fuse)
        for rb, fb in zip(rf.refine, ff.refine):
            _copy_res(rb, fb)
    for rm, fm in zip(ref.global_maps, fast.global_maps):
        _copy(rm, fm)
    _copy(ref.global_fuse, fast.global_fuse)
    for rm, fm in zip(ref.category_map, fast.category_map):
        _copy(rm, fm)
    _copy(ref.classifier[0], fast.head[0])
    out = fast.head[2]
    ref.classifier[2].weight.copy_(out.weight.view_as(ref.classifier[2].weight))
    ref.classifier[2].bias.copy_(out.bias)


def _copy_mge(ref_mge, encoder):
    _copy(ref_mge.raw_point_embed, encoder.embed)
    for fs, rs in zip(encoder.stages, ref_mge.stages):
        if list(fs.cfg.branches) != ["spatial", "normal", "curvature"] or fs.cfg.aggregation != "maa":
            raise ValueError("the reference implements the full model (three branches, MAA) only")
        _copy(rs.linear1, fs.spatial.linear)
        for rb, fb in zip(rs.linear2, fs.blocks):
            _copy_res(rb, fb)
        if rs.surface:
            _copy(rs.norm_embedding, fs.embed["normal"].embed)
            _copy(rs.curv_embedding, fs.embed["curvature"].embed)
            rs.alpha.copy_(fs.aggregate.alpha)
            rs.beta.copy_(fs.aggregate.beta)
            if fs.cfg.maa_tail == "linear":
                _copy(rs.tail, fs.aggregate.tail)
            elif fs.cfg.maa_tail == "residual":
                _copy_res(rs.tail, fs.aggregate.tail)


def _copy_cls_head(ref, fast):
    heads = [m for m in fast.head if not isinstance(m, nn.Dropout)]
    r_lin = [m for m in ref.classifier if isinstance(m, nn.Linear)]
    r_bn = [m for m in ref.classifier if isinstance(m, nn.BatchNorm1d)]
    for i, m in enumerate(heads):
        lin = m if isinstance(m, nn.Linear) else m.linear
        r_lin[i].load_state_dict(lin.state_dict())
        if not isinstance(m, nn.Linear):
            r_bn[i].load_state_dict(m.bn.state_dict())
