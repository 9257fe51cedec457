# @package _global_
# synthetic_long's steps over 5x the training rooms (CPU, about 1 h on the 2-core box):
#   python data/make_synthetic.py --out data/synthetic_more --extra-train 96   # or built on first use
#   python train.py experiment=synthetic_more
# 120 training rooms (the default set's 24 and 96 more), the default set's 6 validation rooms;
# 96 epochs of 60 steps = synthetic_long's 5,760 steps, validation every 4 epochs.
tags: [synthetic, small, long, more_rooms]
data:
  root: ${paths.data_dir}/synthetic_more
  synthetic:
    extra_train: 96
trainer:
  max_epochs: 96
  check_val_every_n_epoch: 4
