# @package _global_
# m32 on ScanNet v2 at 2 cm (4 GPUs):  python train.py experiment=scannet_m32
defaults:
  - override /data: scannet
  - override /model: m32
  - override /trainer: ddp

tags: [scannet, m32]
trainer:
  max_epochs: 256
  check_val_every_n_epoch: 8
  devices: 4
data:
  batch_size: 8            # groups per step over the 4 GPUs (2 each)
  max_voxels: 250000
  augment:
    elastic: [[0.12, 0.08], [0.48, 0.32]]
