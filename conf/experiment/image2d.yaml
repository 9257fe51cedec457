# @package _global_
# The 2D network on the synthetic rooms' labelled frames (CPU):  python train.py experiment=image2d
# Its best checkpoint is what the 3D stage's image features read (docs/TRAINING.md, "2D network").
defaults:
  - override /data: frames
  - override /model: image2d
  - override /loss: image

tags: [synthetic, image2d]
trainer:
  max_epochs: 12            # 7,200 steps of 8 crops, ~35 min on the 2-core box
  check_val_every_n_epoch: 1
