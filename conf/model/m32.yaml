# INS-Conv m32: 7 levels, channels 32..224, 2 blocks per level side.
defaults:
  - small
  - _self_

m: 32
levels: 7
reps: 2
optimizer:
  lr: 0.002
