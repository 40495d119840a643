# PointRCNN-style detector + the full PointeNet plug-in (MGE + DSE with d, KITTI size, 1.43 M
# parameters) at KITTI scale (for a GPU): 16,384 points per frame in the camera's
# field of view, PointRCNN's PointNet++ MSG backbone (4 levels, 4096/1024/256/64 centres,
# radii 0.1-4.0 m, feature propagation to 128 channels) and its stage settings (9,000 / 512
# proposals in training, 100 at test, 512 pooled points per RoI). Train with
#   pointenet detect train --preset pointrcnn-kitti-pointenet --data kitti:/path/to/kitti
# (ImageSets/train.txt and val.txt are used when present). Recipe: ours (AdamW + cosine;
# OpenPCDet trains 80 epochs with a one-cycle Adam schedule).
model:
  name: pointrcnn
  classes: [Car, Pedestrian, Cyclist]
  in_channels: 4
  num_points: 16384
  plugin: mge_dse
  plugin_size: kitti
  plugin_weight: 1.0
  backbone:
    npoints: [4096, 1024, 256, 64]
    radii: [[0.1, 0.5], [0.5, 1.0], [1.0, 2.0], [2.0, 4.0]]
    nsamples: [[16, 32], [16, 32], [16, 32], [16, 32]]
    mlps:
      - [[16, 16, 32], [32, 32, 64]]
      - [[64, 64, 128], [64, 96, 128]]
      - [[128, 196, 256], [128, 196, 256]]
      - [[256, 256, 512], [256, 384, 512]]
    fp_mlps: [[128, 128], [256, 256], [512, 512], [512, 512]]
  rpn:
    head_dim: 128
    pre_nms_train: 9000
    post_nms_train: 512
    pre_nms_test: 9000
    post_nms_test: 100
  rcnn:
    num_points: 512
    local_dim: 128
    merge_dim: 128
    mlps: [128, 256, 512]
    head_dims: [256, 256]
    roi_per_image: 128
    max_detections: 100
data:
  spec: kitti
  num_points: 16384
train:
  epochs: 80
  batch_size: 8
  optimizer: adamw
  lr: 0.003
  min_lr: 0.00003
  weight_decay: 0.01
  scheduler: cosine
  augment: [flip, rotate, scale]
  rotate_range: 0.785
  scale_range: [0.95, 1.05]
  seed: 0
