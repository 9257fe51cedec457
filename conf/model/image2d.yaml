# The 2D network (insconv.image.ImageSegNet) for labelled RGB frames: python train.py experiment=image2d
defaults:
  - optimizer: adamw
  - scheduler: cosine
  - _self_

_target_: insconv.lit.image_module.ImageSegLitModule
_recursive_: false
_convert_: all
in_channels: null         # null: from the data module (3, RGB)
num_classes: 20
width: 16                 # channels of the first level (1/2 resolution); level l has width * 2^l
depth: 4                  # levels: total stride 16
optimizer:
  lr: 0.005
