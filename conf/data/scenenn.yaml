# SceneNN in the same cache layout (prepared by insconv.data.datasets.scenenn).
defaults:
  - synthetic
  - _self_

dataset: scenenn
root: ${paths.data_dir}/scenenn
cache_dir: ${paths.data_dir}/scenenn/cache
raw_root: ${paths.data_dir}/scenenn/raw
voxel_size: 0.02
max_voxels: 250000
num_workers: 4
