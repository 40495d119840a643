# Point-NN (Zhang et al., CVPR 2023), the training-free baseline, on the embedded synthetic shapes:
# `pointenet train --preset pointnn-synthetic` fills its feature memory from the training split.
model:
  name: point-nn
  num_classes: 12
  num_points: 512
  embed_dim: 24
  num_stages: 4
  k: 16
  alpha: 1000
  beta: 100
  gamma: 100
data:
  spec: synthetic
  num_points: 512
  train_size: 1200
  val_size: 240
  test_size: 480
train:
  batch_size: 32
  seed: 0
  # gamma (the similarity sharpness) is chosen on the validation split from this grid, as
  # Point-NN searches it per data set (it searches on the test split; we keep that apart)
  gamma_grid: [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000]
