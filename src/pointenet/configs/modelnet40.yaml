# PointeNet on ModelNet40 (paper Tab. 2): the authors' released configuration, 1,162,456 parameters.
model:
  name: pointenet-cls
  num_classes: 40
  input_features: [xyz]
  num_points: 1024
  embed_dim: 36
  k: 40
  reducers: [2, 2, 2, 2]
  dim_expansion: [2, 2, 2, 1]
  blocks: [1, 1, 1, 1]
  surface_neighbours: [40, 12, null, null]
  alpha: 1000
  beta: 100
  aggregation: maa
  maa_tail: residual        # released ModelNet40 code: residual pair of linears after eq. 7
  surface_embedding: linear # released code: linear + BN + ReLU (the paper writes PosE)
  offset_norm: std
  keep_unused: true         # allocate the unused surface branches of stages 3-4, as released
data:
  spec: modelnet40
  num_points: 1024
train:
  epochs: 300
  batch_size: 32
  optimizer: sgd
  lr: 0.1
  min_lr: 0.005
  momentum: 0.9
  weight_decay: 0.0002
  scheduler: cosine
  label_smoothing: 0.2
  augment: [scale_translate, shuffle]
  scale_range: [0.6667, 1.5]
  translate_range: 0.2
  voting: 10
