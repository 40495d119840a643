"""PointeNet networks: the shape classifier and the part segmenter (MGE encoder + task heads)."""

from __future__ import annotations

import torch
from torch import nn

from ..nn import MGE, LinearBN, ResidualBlock, max_mean_pool
from ..nn.fused import in_place_eval
from ..nn.layers import residual_chain_
from ..ops import three_nn_interpolate
from .inputs import check_input, feature_channels, input_features
from .registry import register_model


def _encoder(features, embed_dim, k, reducers, dim_expansion, blocks, surface_neighbours,
             **stage_kwargs) -> MGE:
    return MGE(feature_channels(features), embed_dim, k, reducers, dim_expansion, blocks,
               surface_neighbours, **stage_kwargs)


@register_model("pointenet-cls", task="classification")
class PointeNetCls(nn.Module):
    """PointeNet shape classifier: MGE, global max + mean pooling, a 3-layer MLP head.

    Input ``points [B, N, 3+]`` (xyz, then normals if ``input_features`` asks for them); output
    logits ``[B, num_classes]``. Eval mode is invariant to the order of the points up to the FPS
    start point (index 0) and exact ties.
    """

    def __init__(self, num_classes: int = 40, input_features: tuple[str, ...] = ("xyz",),
                 num_points: int = 1024, embed_dim: int = 36, k: int = 40,
                 reducers: tuple[int, ...] = (2, 2, 2, 2), dim_expansion: tuple[int, ...] = (2, 2, 2, 1),
                 blocks: tuple[int, ...] = (1, 1, 1, 1),
                 surface_neighbours: tuple[int | None, ...] = (40, 12, None, None),
                 head_dims: tuple[int, ...] = (512, 256), dropout: float = 0.5, **stage_kwargs):
        super().__init__()
        self.input_features, self.num_classes, self.num_points = list(input_features), num_classes, num_points
        self.encoder = _encoder(self.input_features, embed_dim, k, list(reducers), list(dim_expansion),
                                list(blocks), list(surface_neighbours), **stage_kwargs)
        layers, d = [], self.encoder.dims[-1]
        for h in head_dims:
            layers += [LinearBN(d, h, bias=True), nn.Dropout(dropout)]
            d = h
        self.head = nn.Sequential(*layers, nn.Linear(d, num_classes))

    def min_points(self) -> int:
        """Fewest points per cloud the network can group."""
        return self.encoder.min_points()

    def features(self, points: torch.Tensor) -> torch.Tensor:
        """Global shape descriptor ``[B, dims[-1]]`` (before the head)."""
        check_input(points, self.min_points())
        levels = self.encoder(points[..., :3], input_features(points, self.input_features))
        return max_mean_pool(levels[-1][1], dim=1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(points))


class FeaturePropagation(nn.Module):
    """Decoder step: 3-NN interpolation up one level, concat with the skip features, fuse, refine.

    Shapes: dense xyz ``[B, N, 3]``, skip ``[B, N, C_skip]``, sparse xyz ``[B, S, 3]``, sparse
    feat ``[B, S, C]`` -> ``[B, N, out_dim]``.
    """

    def __init__(self, in_dim: int, out_dim: int, blocks: int):
        super().__init__()
        self.fuse = LinearBN(in_dim, out_dim, bias=True)
        self.refine = nn.Sequential(*[ResidualBlock(out_dim, out_dim) for _ in range(blocks)])

    def forward(self, xyz, skip, src_xyz, src_feat):
        up = three_nn_interpolate(xyz, src_xyz, src_feat)
        f = self.fuse(torch.cat([skip, up], -1))
        if not in_place_eval(self.training):
            return self.refine(f)
        residual_chain_(self.refine, f.view(-1, f.shape[-1]))  # eval: residual sums in place
        return f


class Decoder(nn.ModuleList):
    """Feature-propagation decoder over MGE levels: one :class:`FeaturePropagation` per stage, from
    the coarsest level back to the input points.

    Args: enc_dims: the encoder's level widths (``MGE.dims``, finest first); decoder_dims,
    decoder_blocks: output width and residual blocks of each step (coarsest first).
    """

    def __init__(self, enc_dims: list[int], decoder_dims: tuple[int, ...], decoder_blocks: tuple[int, ...]):
        enc = enc_dims[::-1]  # deepest first
        if len(decoder_dims) != len(enc) - 1 or len(decoder_blocks) != len(decoder_dims):
            raise ValueError(f"decoder_dims and decoder_blocks need {len(enc) - 1} entries (one per stage), "
                             f"got {len(decoder_dims)} and {len(decoder_blocks)}")
        dec = [enc[0], *decoder_dims]
        super().__init__(FeaturePropagation(dec[i] + enc[i + 1], dec[i + 1], decoder_blocks[i])
                         for i in range(len(decoder_dims)))
        self.out_dim = dec[-1]

    def forward(self, levels: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """``levels`` as returned by :class:`~pointenet.nn.MGE` (finest first) -> features of the
        finest level's points ``[B, N_0, out_dim]``."""
        levels = levels[::-1]
        x = levels[0][1]
        for i, fp in enumerate(self):
            (xyz, skip), (src_xyz, _) = levels[i + 1], levels[i]
            x = fp(xyz, skip, src_xyz, x)
        return x


@register_model("pointenet-partseg", task="partseg")
class PointeNetPartSeg(nn.Module):
    """PointeNet part segmenter: MGE encoder, feature-propagation decoder, global context and a
    category token (one-hot object category), per-point head.

    Input ``points [B, N, 6]`` (xyz + normals by default) and ``category [B]`` int64 (or one-hot
    ``[B, num_categories]``); output per-point part logits ``[B, N, num_parts]``.
    """

    def __init__(self, num_parts: int = 50, num_categories: int = 16,
                 input_features: tuple[str, ...] = ("xyz", "normal"), num_points: int = 2048,
                 embed_dim: int = 66, k: int = 32, reducers: tuple[int, ...] = (4, 4, 4, 4),
                 dim_expansion: tuple[int, ...] = (2, 2, 2, 2), blocks: tuple[int, ...] = (1, 1, 1, 1),
                 surface_neighbours: tuple[int | None, ...] = (32, 16, None, None),
                 decoder_dims: tuple[int, ...] = (512, 256, 128, 128),
                 decoder_blocks: tuple[int, ...] = (4, 4, 4, 4), global_dim: int = 64,
                 category_dim: int = 64, head_dim: int = 128, dropout: float = 0.5, **stage_kwargs):
        super().__init__()
        self.input_features, self.num_points = list(input_features), num_points
        self.num_parts, self.num_categories = num_parts, num_categories
        self.encoder = _encoder(self.input_features, embed_dim, k, list(reducers), list(dim_expansion),
                                list(blocks), list(surface_neighbours), **stage_kwargs)
        enc = self.encoder.dims[::-1]  # deepest first
        self.decoder = Decoder(self.encoder.dims, decoder_dims, decoder_blocks)
        self.global_maps = nn.ModuleList(LinearBN(d, global_dim, bias=True) for d in enc)
        self.global_fuse = LinearBN(global_dim * len(enc), global_dim, bias=True)
        self.category_map = nn.Sequential(LinearBN(num_categories, category_dim, bias=True),
                                          LinearBN(category_dim, category_dim, bias=True))
        # As released: BN then dropout with no activation between the two head linears.
        self.head = nn.Sequential(LinearBN(global_dim + category_dim + self.decoder.out_dim, head_dim, bias=True, act=False),
                                  nn.Dropout(dropout), nn.Linear(head_dim, num_parts))

    def _one_hot(self, category: torch.Tensor, batch: int) -> torch.Tensor:
        if category.dim() == 1:
            if category.shape[0] != batch:
                raise ValueError(f"category has {category.shape[0]} entries for a batch of {batch}")
            if category.min() < 0 or category.max() >= self.num_categories:
                raise ValueError(f"category ids must be in [0, {self.num_categories})")
            return nn.functional.one_hot(category.long(), self.num_categories).float()
        if category.shape != (batch, self.num_categories):
            raise ValueError(f"category must be [B] ids or [B, {self.num_categories}] one-hot, "
                             f"got {list(category.shape)}")
        return category.float()

    def min_points(self) -> int:
        """Fewest points per cloud the network can group."""
        return self.encoder.min_points()

    def forward(self, points: torch.Tensor, category: torch.Tensor) -> torch.Tensor:
        check_input(points, self.min_points())
        levels = self.encoder(points[..., :3], input_features(points, self.input_features))
        x = self.decoder(levels)
        levels = levels[::-1]
        pooled = [m(f).amax(1) for m, (_, f) in zip(self.global_maps, levels)]
        context = self.global_fuse(torch.cat(pooled, -1))
        token = self.category_map(self._one_hot(category, points.shape[0]))
        N = x.shape[1]
        x = torch.cat([x, context.unsqueeze(1).expand(-1, N, -1), token.unsqueeze(1).expand(-1, N, -1)], -1)
        return self.head(x)
