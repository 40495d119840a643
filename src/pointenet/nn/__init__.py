"""Learnable building blocks: PosE-weighted spatial encoding, MLGA, MAA, MGE, DSE.

The modules state the paper's mathematics; the fused CPU kernels they dispatch to live in
:mod:`pointenet.nn.fused`.
"""

from .dse import DSE, distance_focal_loss, focal_loss
from .fused import sync_batchnorm
from .layers import LinearBN, ResidualBlock
from .maa import MAA, ConcatAggregation
from .mge import MGE, MLGA, SpatialEncoding, StageConfig, SurfaceEmbedding, max_mean_pool, normalise_offsets

__all__ = ["DSE", "distance_focal_loss", "focal_loss", "LinearBN", "ResidualBlock", "sync_batchnorm", "MAA",
           "ConcatAggregation", "MGE", "MLGA", "SpatialEncoding", "StageConfig", "SurfaceEmbedding", "max_mean_pool",
           "normalise_offsets"]
