# Single-stage host of the plug-in on the simulator, row 3: slim PointSSD + MGE + DSE without the
# distance factor (standard focal loss).
# The det-sim-ssd*.yaml presets are identical except `model.plugin` (and `plugin_args`); their backbone, plug-in
# size, data and train sections are those of the det-sim*.yaml (PointRCNN) presets, only the
# detector head differs (model point-ssd: per-point class and vote heads, box heads on the features
# grouped at the voted centres, centre-ness-aware scores, rotated NMS per class;
# pointenet.models.detector.single_stage).
model:
  name: point-ssd
  classes: [Car, Pedestrian, Cyclist]
  in_channels: 4
  num_points: 8192
  plugin: mge_dse_nod
  plugin_size: slim
  plugin_weight: 1.0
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
  head:
    head_dims: [64, 64]  # hidden widths of the class and box heads
    aggregate: vote      # box heads on features grouped around voted centres (3DSSD's candidate layer)
    candidates: 128      # per class, its best scoring points of the frame, whose votes become box origins
    candidate_sampling: fps  # farthest point sampling of the voted centres of each class's 4 x 128 best points
    vote_radii: [1.6, 3.2]
    vote_nsamples: [16, 32]
    vote_mlps: [[64, 128], [64, 128]]
    beta: 0.111          # smooth-L1 beta of the residual box code
    corner_weight: 1.0
    pre_nms: 1024        # best scoring points decoded at inference
    score_thresh: 0.05
    nms_thresh: 0.1      # BEV IoU of the per-class rotated NMS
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
