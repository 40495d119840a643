# PointeNet on ScanObjectNN PB_T50_RS (paper Tab. 3): the authors' released configuration, 4,702,931 parameters.
model:
  name: pointenet-cls
  num_classes: 15
  input_features: [xyz, height]
  num_points: 1024
  embed_dim: 90
  k: 40
  reducers: [2, 2, 2, 2]
  dim_expansion: [2, 2, 2, 1]
  blocks: [2, 1, 1, 1]
  surface_neighbours: [40, 20, 10, null]
  alpha: 1000
  beta: 100
  aggregation: maa
  maa_tail: linear          # released ScanObjectNN code: one linear + BN + ReLU after eq. 7
  surface_embedding: linear
  offset_norm: std          # the paper's eq. 4; the release divides by the per-axis max (maxabs)
  keep_unused: true
data:
  spec: scanobjectnn
  num_points: 1024
train:
  epochs: 300
  batch_size: 32
  optimizer: adamw
  lr: 0.002
  min_lr: 0.0
  weight_decay: 0.05
  scheduler: cosine
  label_smoothing: 0.5
  augment: [scale_translate, shuffle]
  scale_range: [0.6667, 1.5]
  translate_range: 0.2
