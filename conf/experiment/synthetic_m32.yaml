# @package _global_
# m32 on the synthetic rooms (GPU):  python train.py experiment=synthetic_m32
defaults:
  - override /model: m32
  - override /trainer: gpu

tags: [synthetic, m32]
trainer:
  max_epochs: 200
  check_val_every_n_epoch: 5
data:
  batch_size: 4
  max_voxels: null        # whole rooms
  num_workers: 4
  augment:
    elastic: [[0.2, 0.04], [0.8, 0.16]]
