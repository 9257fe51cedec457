# @package _global_
# a few batches per epoch, 3 epochs
defaults:
  - default

trainer:
  max_epochs: 3
  limit_train_batches: 4
  limit_val_batches: 2
  check_val_every_n_epoch: 1
