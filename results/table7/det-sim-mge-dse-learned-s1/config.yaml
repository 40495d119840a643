model:
  name: pointrcnn
  classes:
  - Car
  - Pedestrian
  - Cyclist
  in_channels: 4
  num_points: 8192
  plugin: mge_dse
  plugin_size: slim
  plugin_weight: 1.0
  plugin_args:
    distance_target: learned
  box_coder: bin
  head_norm: bn
  backbone:
    npoints:
    - 1024
    - 256
    - 64
    - 16
    radii:
    - - 0.2
      - 1.0
    - - 1.0
      - 2.0
    - - 2.0
      - 4.0
    - - 4.0
      - 8.0
    nsamples:
    - - 16
      - 32
    - - 16
      - 32
    - - 16
      - 32
    - - 16
      - 32
    mlps:
    - - - 16
        - 16
        - 32
      - - 16
        - 16
        - 32
    - - - 32
        - 32
        - 64
      - - 32
        - 32
        - 64
    - - - 64
        - 64
        - 128
      - - 64
        - 64
        - 128
    - - - 128
        - 128
        - 256
      - - 128
        - 128
        - 256
    fp_mlps:
    - - 64
      - 64
    - - 64
      - 64
    - - 128
      - 128
    - - 128
      - 128
  rpn:
    head_dim: 64
    pre_nms_train: 512
    post_nms_train: 64
    pre_nms_test: 1024
    post_nms_test: 50
    nms_test: 0.7
    beta: 0.111
    proposal_nms: per_class
  rcnn:
    num_points: 128
    local_dim: 32
    merge_dim: 64
    mlps:
    - 64
    - 128
    head_dims:
    - 128
    roi_per_image: 64
    max_detections: 50
data:
  spec: simulated
  num_points: 8192
  train_size: 1000
  val_size: 100
  test_size: 300
  frame_seed: 0
  sampling: range_weighted
  cache: auto
train:
  epochs: 5
  batch_size: 2
  optimizer: adamw
  lr: 0.003
  min_lr: 0.0001
  weight_decay: 0.01
  scheduler: cosine
  schedule_per: step
  warmup_epochs: 0.5
  grad_clip: 10.0
  augment:
  - flip
  - rotate
  - scale
  rotate_range: 0.785
  scale_range:
  - 0.95
  - 1.05
  seed: 1
