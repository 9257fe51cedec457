# @package _global_
# overfit one batch (a sanity check of the model + losses)
defaults:
  - default

trainer:
  max_epochs: 30
  overfit_batches: 1
  detect_anomaly: false
data:
  augment:
    enabled: false
