# @package _global_
# fast_dev_run: one training and one validation batch, nothing written.
defaults:
  - default

trainer:
  fast_dev_run: true
  detect_anomaly: false
