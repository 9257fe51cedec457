# The embedded synthetic rooms (24 train / 6 val, 5 cm), built on first use.
_target_: insconv.data.train.datamodule.InsConvDataModule
_convert_: all
dataset: synthetic
root: ${paths.data_dir}/synthetic
cache_dir: null           # default: <root>/cache
raw_root: null
split_dir: null           # scannetv2_<split>.txt files (default: root)
train_split: train
val_split: val
val_fraction: 0.2         # hash split when there are no split files
voxel_size: 0.05
features: [color]         # color (3) | normal (3) | tsdf (1) | image2d (41, needs image2d): model.in_channels follows
num_partial: 2            # K partial scenes per group
completeness:             # level distribution of the partial scenes (nearest cached level)
  distribution: uniform   # uniform | beta | choice
  low: 0.1
  high: 0.9
augment:
  enabled: true
  rotate_z: 180.0
  rotate_z_step: 0.0      # > 0: headings on multiples of it (90 + scale [1, 1]: exact on the voxel grid)
  flip_x: 0.5
  flip_y: 0.0
  scale: [0.9, 1.1]
  elastic: []             # e.g. [[0.2, 0.04], [0.8, 0.16]]  (granularity m, magnitude m)
  translate: 3.2           # m, uniform per axis: varies the phase of every pooling level
  brightness: 0.05
  contrast: 0.1
  color_gain: 0.03
max_voxels: 5000          # crop training groups to about this many complete voxels (null: whole
                          # rooms); with batch_size 2 a step holds the voxels of one 10k crop
partial_source: auto      # auto | cache | sweep
val_levels: null          # default: K evenly spaced levels
val_max_voxels: null
batch_size: 2             # groups per step over all processes: >= 2 rooms in every BatchNorm (one
                          # room per step teaches per-room normalisation that no running statistic
                          # reproduces; several processes share their statistics, trainer=ddp_cpu)
val_batch_size: 1
num_workers: 1
pin_memory: false
persistent_workers: true
seed: ${seed}
max_scenes: null
synthetic: null           # SyntheticConfig fields of the set to build (null: 24 train / 6 val, 5 cm)
build_workers: 2          # processes building the synthetic set on first use
image2d: null             # the 2D network of the image2d input (data=synthetic_image2d):
                          # {_target_: insconv.lit.checkpoint.image_features, checkpoint: <2D ckpt>, frame_step: 1}
