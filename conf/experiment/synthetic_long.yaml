# @package _global_
# The main job's recipe for 6x its steps (CPU, about 1.2 h on the 2-core box):
#   python train.py experiment=synthetic_long
# Same network, data and losses as `make train`; 480 epochs of 12 steps, the cosine schedule over
# all of them, validation every 20 epochs.
tags: [synthetic, small, long]
trainer:
  max_epochs: 480
  check_val_every_n_epoch: 20
