# @package _global_
# The main job with the 2D network's image features beside colour (the Semantic Projection input):
#   python train.py experiment=image2d                                      # the 2D network first
#   python train.py experiment=synthetic_image2d data.image2d.checkpoint=<its best checkpoint>
# prepare_data back-projects the 2D network's class probabilities of every frame onto the voxels
# and aggregates them per completeness level (cached beside the reconstructions, keyed by the checkpoint).
tags: [synthetic, small, image2d]
data:
  features: [color, image2d]
  image2d:
    _target_: insconv.lit.checkpoint.image_features
    checkpoint: null        # required: the 2D network's best checkpoint
    frame_step: 1
    batch_size: 8
    device: cpu
