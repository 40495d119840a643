"""Non-learnable geometry ops (pure PyTorch, CPU and CUDA, batched).

Conventions: coordinates ``[B, N, 3]``, features channels-last ``[B, N, C]``, neighbourhoods
``[B, G, K, C]``.
"""

from .fps import farthest_point_sample
from .gather import gather
from .geometry import local_covariance, normal_curvature, sym3_eigh
from .interpolate import three_nn_interpolate
from .knn import knn, square_distance
from .pose import pose

__all__ = ["farthest_point_sample", "gather", "knn", "square_distance", "local_covariance",
           "normal_curvature", "sym3_eigh", "pose", "three_nn_interpolate"]
