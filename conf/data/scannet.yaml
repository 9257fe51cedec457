# ScanNet v2: raw_root holds scans/ and scannetv2_{train,val}.txt; the cache is built there
# by prepare_data on first use (with reconstructions when the exported frames exist).
defaults:
  - synthetic
  - _self_

dataset: scannet
root: ${paths.data_dir}/scannet
cache_dir: ${paths.data_dir}/scannet/cache
raw_root: ${paths.data_dir}/scannet/raw
split_dir: null           # default: raw_root
voxel_size: 0.02
max_voxels: 250000
num_workers: 4
