"""Non-learnable geometry ops (pure PyTorch, CPU and CUDA, batched).

Conventions: coordinates ``[B, N, 3]``, features channels-last ``[B, N, C]``, neighbourhoods
``[B, G, K, C]``.
"""

from .fps import farthest_point_sample
from .gather import gather
from .geometry import local_covariance, normal_curvature, sym3_eigh
from .grouping import ball_query, group_points, spread_ball_query
from .interpolate import three_nn_interpolate
from .knn import knn, square_distance
from .pose import pose, pose_difference, pose_factors, pose_table

__all__ = ["farthest_point_sample", "gather", "knn", "square_distance", "local_covariance",
           "normal_curvature", "sym3_eigh", "pose", "pose_difference", "pose_factors", "pose_table", "three_nn_interpolate",
           "ball_query", "group_points", "spread_ball_query"]

from .boxes import (bev_corners, bev_iou, bev_iou_aligned, box_corners, enlarge_boxes, iou_3d,  # noqa: E402
                    iou_3d_aligned, limit_period, nms_rotated, points_in_boxes, points_in_boxes_index)

__all__ += ["box_corners", "bev_corners", "points_in_boxes", "points_in_boxes_index", "bev_iou",
            "bev_iou_aligned", "iou_3d", "iou_3d_aligned", "nms_rotated", "ResidualCoder", "BinBasedCoder",
            "limit_period", "enlarge_boxes"]


def __getattr__(name: str):
    """``BinBasedCoder``, ``ResidualCoder``: moved to :mod:`pointenet.models.detector.coders`
    (importable from here until the next release)."""
    from . import boxes
    if name in boxes._MOVED:
        return getattr(boxes, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
