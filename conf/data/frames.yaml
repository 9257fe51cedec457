# Labelled RGB frames of the embedded synthetic rooms (24 train / 6 val scans, 320 x 240) for the
# 2D network; data=frames data.dataset=scannet data.root=<ScanNet root> for ScanNet's exported frames.
_target_: insconv.data.train.datamodule.FrameDataModule
_convert_: all
dataset: synthetic
root: ${paths.data_dir}/synthetic
split_dir: null           # scannetv2_<split>.txt files (default: root)
train_split: train
val_split: val
val_fraction: 0.2         # hash split when there are no split files
frame_step: 1             # training frames: every k-th
val_frame_step: 10        # validation frames: every k-th (whole frames)
augment:
  enabled: true
  flip: 0.5
  crop: [128, 160]        # height, width of the random training crop
  brightness: 0.05
  contrast: 0.1
  color_gain: 0.03
batch_size: 8
val_batch_size: 8
num_workers: 1
pin_memory: false
persistent_workers: true
seed: ${seed}
max_scenes: null
synthetic: null           # SyntheticConfig fields of the set to build (null: 24 train / 6 val, 5 cm)
build_workers: 2
pixel_masks: null         # the pixels each frame brings new (the sparse 2D network's training sets): see
                          # conf/experiment/image2d_sparse.yaml
