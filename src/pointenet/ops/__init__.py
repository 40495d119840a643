"""Non-learnable geometry ops (pure PyTorch, CPU and CUDA, batched).

Conventions: coordinates ``[B, N, 3]``, features channels-last ``[B, N, C]``, neighbourhoods
``[B, G, K, C]``.
"""

from .fps import farthest_point_sample
from .gather import gather
from .geometry import local_covariance, normal_curvature, sym3_eigh
from .interpolate import three_nn_interpolate
from .knn import knn, square_distance
from .pose import pose, pose_difference, pose_factors, pose_table

__all__ = ["farthest_point_sample", "gather", "knn", "square_distance", "local_covariance",
           "normal_curvature", "sym3_eigh", "pose", "pose_difference", "pose_factors", "pose_table", "three_nn_interpolate"]

from .boxes import (BinBasedCoder, ResidualCoder, bev_corners, bev_iou, bev_iou_aligned, box_corners,  # noqa: E402
                    enlarge_boxes, iou_3d, iou_3d_aligned, limit_period, nms_rotated, points_in_boxes,
                    points_in_boxes_index)

__all__ += ["box_corners", "bev_corners", "points_in_boxes", "points_in_boxes_index", "bev_iou",
            "bev_iou_aligned", "iou_3d", "iou_3d_aligned", "nms_rotated", "ResidualCoder", "BinBasedCoder",
            "limit_period", "enlarge_boxes"]
