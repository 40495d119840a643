"""Learnable building blocks: PosE-weighted spatial encoding, MLGA, MAA, MGE, heads."""

from .layers import LinearBN, ResidualBlock
from .maa import MAA, ConcatAggregation
from .mge import MGE, MLGA, SpatialEncoding, StageConfig, SurfaceEmbedding, max_mean_pool, normalise_offsets

__all__ = ["LinearBN", "ResidualBlock", "MAA", "ConcatAggregation", "MGE", "MLGA", "SpatialEncoding",
           "StageConfig", "SurfaceEmbedding", "max_mean_pool", "normalise_offsets"]
