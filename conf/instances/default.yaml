# @package _global_
# Instance evaluation of full-scene inference: eval.py and the validation of train.py.
clustering:
  _target_: insconv.online.clustering.InstanceClusterer
  embed_threshold: 0.5
  min_size: 10
  connectivity: 26
min_region_size: 10      # smallest evaluated instance (voxels; ScanNet uses 100 mesh vertices)
