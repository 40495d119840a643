"""The PointRCNN-style detector under its former module name: the public names of
:mod:`pointenet.models.detector` (and :func:`~pointenet.ops.grouping.ball_query`), importable from
here until the next release."""

from ..ops.grouping import ball_query
from .detector import (CLASSES, KITTI_BACKBONE, MEAN_SIZES, PLUGINS, RCNN_DEFAULTS, RPN_DEFAULTS, BinBasedCoder,
                       PointNet2Backbone, PointRCNN, Propagation, RefineNet, ResidualCoder, SetAbstraction,
                       boxes_from_canonical, boxes_to_canonical, canonical_transform, point_targets,
                       sample_roi_points)

__all__ = ["PointRCNN", "CLASSES", "MEAN_SIZES", "PLUGINS", "KITTI_BACKBONE", "RPN_DEFAULTS", "RCNN_DEFAULTS",
           "PointNet2Backbone", "SetAbstraction", "Propagation", "RefineNet", "BinBasedCoder", "ResidualCoder",
           "canonical_transform", "boxes_to_canonical", "boxes_from_canonical", "point_targets",
           "sample_roi_points", "ball_query"]
