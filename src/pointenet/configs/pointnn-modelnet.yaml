# Point-NN (Zhang et al., CVPR 2023) with its ModelNet40 settings: 1024 points, embedding 72,
# 4 stages, k 90, PosE alpha 1000 beta 100. Use with --data folder:ROOT or modelnet40:ROOT.
model:
  name: point-nn
  num_classes: 40
  num_points: 1024
  embed_dim: 72
  num_stages: 4
  k: 90
  alpha: 1000
  beta: 100
  gamma: 100
data:
  spec: folder
  num_points: 1024
train:
  batch_size: 16
  seed: 0
  # gamma (the similarity sharpness) is chosen on the validation split from this grid, as
  # Point-NN searches it per data set (it searches on the test split; we keep that apart)
  gamma_grid: [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000]
