# PointeNet part segmentation on ShapeNetPart (paper Tab. 1): the authors' released configuration, 8,685,232 parameters.
model:
  name: pointenet-partseg
  num_parts: 50
  num_categories: 16
  input_features: [xyz, normal]
  num_points: 2048
  embed_dim: 66
  k: 32
  reducers: [4, 4, 4, 4]
  dim_expansion: [2, 2, 2, 2]
  blocks: [1, 1, 1, 1]
  surface_neighbours: [32, 16, null, null]
  decoder_dims: [512, 256, 128, 128]
  decoder_blocks: [4, 4, 4, 4]
  global_dim: 64
  category_dim: 64
  alpha: 1000
  beta: 100
  aggregation: maa
  maa_tail: linear
  surface_embedding: linear
  offset_norm: std
  keep_unused: true
data:
  spec: shapenetpart
  num_points: 2048
train:
  epochs: 350
  batch_size: 32
  optimizer: adam
  lr: 0.003
  weight_decay: 0.0
  scheduler: step
  step_size: 40
  gamma: 0.5
  label_smoothing: 0.0
  augment: [scale_translate]
  scale_range: [0.6667, 1.5]
  translate_range: 0.2
  miou_protocol: pointnet2  # or 'release' (parts absent from the ground truth skipped)
