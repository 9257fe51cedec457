# CPU-sized network (main job, tests): m=16, 5 levels, 1 block per level side.
defaults:
  - optimizer: adamw
  - scheduler: cosine
  - _self_

_target_: insconv.lit.module.InsConvLitModule
_recursive_: false
_convert_: all
in_channels: null         # null: from data.features
m: 16
levels: 5
reps: 1
num_classes: 20
embed_dim: 8
bn_recalibration: 32      # BatchNorm statistics recomputed from the epoch's last 32 groups before validation
optimizer:
  lr: 0.01
# validation instance AP: conf/instances (absent where a task composes a model alone, e.g. export)
clustering: ${oc.select:clustering,null}
min_region_size: ${oc.select:min_region_size,10}
