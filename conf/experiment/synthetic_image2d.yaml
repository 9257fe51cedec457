# @package _global_
# The main job with the 2D network's image features beside colour (conf/data/synthetic_image2d.yaml):
#   python train.py experiment=image2d                                      # the 2D network first
#   python train.py experiment=synthetic_image2d data.image2d.checkpoint=<its best checkpoint>
defaults:
  - override /data: synthetic_image2d

tags: [synthetic, small, image2d]
