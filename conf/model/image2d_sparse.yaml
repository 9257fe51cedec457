# SCN's sparse form of the 2D network (insconv.image.sparse_network.SparsePixelNet): the pixels a frame
# brings new, convolved as a sparse set with the project's engine: python train.py experiment=image2d_sparse
defaults:
  - image2d
  - _self_

network: sparse
