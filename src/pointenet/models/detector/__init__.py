"""Point-based 3D detectors, pure PyTorch, with PointeNet as a plug-in: PointRCNN-style two-stage
(:class:`PointRCNN`, model ``pointrcnn``) and 3DSSD-style single-stage (:class:`PointSSD`, model
``point-ssd``, :mod:`~pointenet.models.detector.single_stage`).

Shi et al., "PointRCNN: 3D Object Proposal Generation and Detection from Point Cloud" (CVPR 2019),
as the PointeNet paper uses it (§4, Tab. 4 and 7), rebuilt from our ops:

1. **Backbone** (:class:`~.backbone.PointNet2Backbone`): PointNet++ with multi-scale grouping, four
   set-abstraction levels (FPS, radius-limited kNN grouping, shared MLP, max-pool) and feature
   propagation back to every input point: ``[B, N, C_b]``.
2. **Plug-in** (``plugin: mge | mge_dse | mge_dse_nod``): a
   :class:`~pointenet.models.scene.PointeNetPlugin` on the same points; its ``features`` are
   concatenated to the backbone's, row by row, before both stages, and its DSE loss is added.
3. **Stage 1** (proposals): per point, class logits (sigmoid focal loss, one per class; the
   foreground score is the largest) and a box: bin-based
   (:class:`~pointenet.models.detector.coders.BinBasedCoder`, ``box_coder="bin"``) or residual
   against a box of the class's mean size on the point, heading as sin / cos
   (:class:`~pointenet.models.detector.coders.ResidualCoder`, ``box_coder="residual"``); the
   boxes of the best scoring points go through rotated NMS to a fixed number of proposals.
4. **Stage 2** (refinement): points inside each enlarged proposal are pooled with their features,
   reflectance, stage-1 score and depth, transformed into the proposal's canonical frame (origin
   at its centre, x along its heading), and a small PointNet regresses a residual box
   (:class:`~pointenet.models.detector.coders.ResidualCoder` against the proposal) and a
   confidence trained to the proposal's 3D IoU with its ground truth; ``head_norm`` (``bn`` or
   ``none``) sets the normalisation of this network.

Multi-class: Car, Pedestrian and Cyclist share one network; stage 1 has one logit per class, the
arg-max class picks the mean size of the box coder, and a proposal keeps its class in stage 2.

``forward(points [B, N, 3 + extra])`` in eval mode returns one dict per frame: ``boxes [K, 7]``
(LiDAR frame, (x, y, z centre, l, w, h, yaw)), ``scores [K]``, ``labels [K]`` (index into
``classes``), and the per-point ``seg_scores [N]`` (stage 1) and ``dse_scores [N]`` (the plug-in's
DSE foreground probability, or None). In training mode, ``forward(points, gt_boxes, gt_labels)``
(one ``[M_b, 7]`` / ``[M_b]`` tensor per frame; label -1 marks objects of other types, ignored)
returns a dict of scalar losses (``loss`` the total) and ``seg_correct`` / ``seg_count`` (stage-1
point accuracy). Joint end-to-end training; as in OpenPCDet, stage 2 sees detached proposals
and features, and the ground-truth boxes, jittered in their own frames (centre noise along each box's length,
width and height), are added to its proposals while training.

Files by role: ``backbone.py`` (PointNet++ MSG backbone; its grouping op is
:mod:`pointenet.ops.grouping`), ``coders.py`` (the box codes and the bin-based loss),
``targets.py`` (stage-1 point labels, stage-2 RoI sampling), ``canonical.py`` (RoI frames),
``heads.py`` (RoI pooling and the refinement network), ``losses.py`` (both stages' losses),
``detector.py`` (:class:`PointRCNN`, which ties them together, on :class:`PointDetector`, the
backbone, plug-in features and labels both detectors share), ``single_stage.py``
(:class:`PointSSD`: a dense head on the same features, on every point or, with
``head.aggregate: vote``, on features grouped around the voted centres of each class's best
points; a residual box code, centre-ness-aware class scores, rotated NMS per class).
"""

from .backbone import KITTI_BACKBONE, PointNet2Backbone, Propagation, SetAbstraction
from .canonical import boxes_from_canonical, boxes_to_canonical, canonical_transform
from .coders import BinBasedCoder, ResidualCoder
from .detector import (BOX_CODERS, CLASSES, MEAN_SIZES, PLUGINS, RCNN_DEFAULTS, RPN_DEFAULTS, PointDetector,
                       PointRCNN, point_boxes)
from .heads import RefineNet, sample_roi_points
from .single_stage import SSD_DEFAULTS, PointSSD, centreness, nms_per_class, soft_focal_loss
from .targets import point_targets

__all__ = ["PointRCNN", "CLASSES", "MEAN_SIZES", "PLUGINS", "BOX_CODERS", "KITTI_BACKBONE", "RPN_DEFAULTS",
           "RCNN_DEFAULTS", "PointNet2Backbone", "SetAbstraction", "Propagation", "RefineNet", "BinBasedCoder",
           "ResidualCoder", "canonical_transform", "boxes_to_canonical", "boxes_from_canonical", "point_targets",
           "sample_roi_points", "PointSSD", "SSD_DEFAULTS", "PointDetector", "point_boxes", "centreness",
           "nms_per_class", "soft_focal_loss"]
