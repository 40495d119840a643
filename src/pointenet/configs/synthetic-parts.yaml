# The embedded default job for part segmentation: a small PointeNet segmenter on procedurally
# composed objects with part labels (4 categories, 10 parts), sized for a CPU.
model:
  name: pointenet-partseg
  num_parts: 10
  num_categories: 4
  input_features: [xyz, normal]
  num_points: 512
  embed_dim: 24
  k: 16
  reducers: [4, 4, 4]
  dim_expansion: [2, 2, 2]
  blocks: [1, 1, 1]
  surface_neighbours: [16, 8, null]
  decoder_dims: [128, 64, 64]
  decoder_blocks: [1, 1, 1]
  global_dim: 32
  category_dim: 32
  head_dim: 64
  alpha: 1000
  beta: 100
  aggregation: maa
  maa_tail: linear
  surface_embedding: linear
  offset_norm: std
data:
  spec: synthetic-parts
  num_points: 512
train:
  epochs: 8
  batch_size: 16
  optimizer: adam
  lr: 0.003
  weight_decay: 0.0
  scheduler: cosine
  min_lr: 0.0001
  label_smoothing: 0.0
  augment: [scale_translate]
  scale_range: [0.8, 1.25]
  translate_range: 0.1
  miou_protocol: pointnet2
  seed: 0
