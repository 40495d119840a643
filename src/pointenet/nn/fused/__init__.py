"""Fused CPU kernels behind the fast paths of :mod:`pointenet.nn`.

The readable modules (:mod:`pointenet.nn.layers`, :mod:`pointenet.nn.mge`) state the paper's
mathematics and dispatch to these kernels where they compute the same thing faster:

- :mod:`.blocks`: the in-cache block sizes, column sums, products and ReLU gradients they share;
- :mod:`.batchnorm`: batch norm with batch statistics over the rows, block by block, forward and
  backward, with SyncBatchNorm over ranks;
- :mod:`.mlga`: an MLGA stage's training-mode kernels, eq. 4's encoding and the last residual
  block with the pooling, as autograd functions.

Each kernel is tested against the autograd composition of the plain ops in
``tests/test_fast_path.py``.
"""

from .batchnorm import (TrainBatchNormAct, backward_coefficients, batch_norm_rows, batch_stats, block_stats,
                        bn_train_backward, bn_train_forward, fused_training, grad_stats, sync_batchnorm, synced,
                        update_running_stats)
from .blocks import (EVAL_BLOCK_BYTES, ONEDNN_PRODUCTS, TRAIN_BLOCK_BYTES, block_rows, column_sum, in_place_eval,
                     product, relu_grad, row_chunks, weight_grad)
from .mlga import (ResidualPoolTrain, ResidualReluPool, SpatialEncodingTrain, encode_train, flat_rows, pair_stats,
                   pairs_by_point, point_sums, pool_block, pool_block_grad, residual_pool_train, residual_relu_pool)

__all__ = ["TrainBatchNormAct", "backward_coefficients", "batch_norm_rows", "batch_stats", "block_stats",
           "bn_train_backward", "bn_train_forward", "fused_training", "grad_stats", "sync_batchnorm", "synced",
           "update_running_stats", "EVAL_BLOCK_BYTES", "TRAIN_BLOCK_BYTES", "ONEDNN_PRODUCTS", "block_rows",
           "column_sum", "in_place_eval", "product", "relu_grad", "row_chunks", "weight_grad", "ResidualPoolTrain",
           "ResidualReluPool", "SpatialEncodingTrain", "encode_train", "flat_rows", "pair_stats", "pairs_by_point",
           "point_sums", "pool_block", "pool_block_grad", "residual_pool_train", "residual_relu_pool"]
