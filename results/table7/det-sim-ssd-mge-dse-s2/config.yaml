model:
  name: point-ssd
  classes:
  - Car
  - Pedestrian
  - Cyclist
  in_channels: 4
  num_points: 8192
  plugin: mge_dse
  plugin_size: slim
  plugin_weight: 1.0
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
  head:
    head_dims:
    - 64
    - 64
    aggregate: vote
    candidates: 128
    candidate_sampling: fps
    vote_radii:
    - 1.6
    - 3.2
    vote_nsamples:
    - 16
    - 32
    vote_mlps:
    - - 64
      - 128
    - - 64
      - 128
    beta: 0.111
    corner_weight: 1.0
    pre_nms: 1024
    score_thresh: 0.05
    nms_thresh: 0.1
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
  seed: 2
