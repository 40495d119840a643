# Table 7 ablation on the simulator, control row: slim detector + MGE + DSE without the distance
# factor, trained with the focal loss without a class weight (alpha none, gamma 2).
# Differs from det-sim-mge-dse-nod only in `model.plugin_args.alpha: null` (that row: alpha 0.25),
# and from det-sim-mge-dse only in d: both have no class weight, and the focal loss here is
# 2 x eq. 8 at the constant d = 1/2 (eq. 8: weight d, exponent 1/d); no distance branch (360
# parameters fewer) and so no distance cross-entropy. Same layers as det-sim-mge-dse-nod.
# Everything else is det-sim-mge-dse.yaml's. Benchmark: 8,192 points per frame (camera field of
# view), simulated KITTI-like frames (pointenet.data.lidar_sim), train / val / test frames from
# disjoint seeds; see docs/detection-results.md.
model:
  name: pointrcnn
  classes: [Car, Pedestrian, Cyclist]
  in_channels: 4
  num_points: 8192
  plugin: mge_dse_nod
  plugin_size: slim
  plugin_weight: 1.0
  plugin_args:
    alpha: null        # focal loss without class weight (det-sim-mge-dse-nod: 0.25); gamma 2
  box_coder: bin       # stage-1 box code: bin (PointRCNN) or residual (sin / cos heading)
  head_norm: bn        # stage-2 refinement network: bn or none
  backbone:
    npoints: [1024, 256, 64, 16]
    radii: [[0.2, 1.0], [1.0, 2.0], [2.0, 4.0], [4.0, 8.0]]
    nsamples: [[16, 32], [16, 32], [16, 32], [16, 32]]
    mlps:
      - [[16, 16, 32], [16, 16, 32]]
      - [[32, 32, 64], [32, 32, 64]]
      - [[64, 64, 128], [64, 64, 128]]
      - [[128, 128, 256], [128, 128, 256]]
    fp_mlps: [[64, 64], [64, 64], [128, 128], [128, 128]]
  rpn:
    head_dim: 64
    pre_nms_train: 512
    post_nms_train: 64
    pre_nms_test: 1024
    post_nms_test: 50
    nms_test: 0.7      # BEV IoU of the test-time proposal NMS (PointRCNN: 0.85), chosen on validation
    beta: 0.111        # smooth-L1 beta of the stage-1 box regression (targets of order 0.1)
    proposal_nms: per_class  # top-k and NMS among each class's points (agnostic: PointRCNN's)
  rcnn:
    num_points: 128
    local_dim: 32
    merge_dim: 64
    mlps: [64, 128]
    head_dims: [128]
    roi_per_image: 64
    max_detections: 50
data:
  spec: simulated
  num_points: 8192
  train_size: 1000
  val_size: 100
  test_size: 300
  frame_seed: 0
  sampling: range_weighted # points kept per frame: range_weighted (weight: squared range; no cliff), stratified (by range band), far (PointRCNN) or random
  cache: auto          # generated frames are kept in ~/.cache/pointenet/simulated
train:
  epochs: 5
  batch_size: 2
  optimizer: adamw
  lr: 0.003
  min_lr: 0.0001
  weight_decay: 0.01
  scheduler: cosine
  schedule_per: step   # the cosine stepped every step, after a linear warm-up
  warmup_epochs: 0.5
  grad_clip: 10.0      # global gradient-norm clip (OpenPCDet's PointRCNN)
  augment: [flip, rotate, scale]
  rotate_range: 0.785
  scale_range: [0.95, 1.05]
  seed: 0
