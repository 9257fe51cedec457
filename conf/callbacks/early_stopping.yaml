# default callbacks + early stopping on val mIoU:  python train.py callbacks=early_stopping
defaults:
  - default
  - _self_

early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: val/miou
  mode: max
  patience: 5
  min_delta: 0.0
  check_finite: true
