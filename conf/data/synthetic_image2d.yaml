# The synthetic rooms with the 2D network's image features beside colour (the Semantic
# Projection input): data=synthetic_image2d data.image2d.checkpoint=<the 2D network's best checkpoint>
# (train it with experiment=image2d). prepare_data back-projects its class probabilities of every
# frame onto the voxels and aggregates them per completeness level (cached beside the
# reconstructions, keyed by the checkpoint); eval.py takes the same two overrides.
defaults:
  - synthetic
  - _self_

features: [color, image2d]
image2d:
  _target_: insconv.lit.checkpoint.image_features
  checkpoint: null        # required
  frame_step: 1           # frames projected: every k-th of the reconstruction's
  batch_size: 8           # frames per 2D forward pass
  device: cpu
  fill_radius: 1          # a voxel no pixel hit takes its hit neighbours' aggregate (2D-only val: 22.0 -> 24.7 % mIoU)
