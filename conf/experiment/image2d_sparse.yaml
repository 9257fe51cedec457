# @package _global_
# SCN's sparse form of the 2D network, trained on the pixels each frame of the synthetic rooms brings
# new (the pixels of the voxels its TSDF change set adds or changes, computed once into the cache):
#   python train.py experiment=image2d_sparse
# online: online.image2d.checkpoint=<its best checkpoint> online.pipeline.image2d_pixels=new
defaults:
  - image2d
  - override /model: image2d_sparse
  - _self_

tags: [synthetic, image2d, sparse]
data:
  pixel_masks:
    _target_: insconv.image.pixel_masks.PixelMasks
    cache_dir: ${data.root}/cache
    voxel_size: 0.05        # the online reconstruction's
    changed: true           # new and changed voxels' pixels (image2d_pixels=new)
trainer:
  max_epochs: 12
