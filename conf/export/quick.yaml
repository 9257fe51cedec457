# Small and fast (tests, smoke runs): procedural rooms at 25 cm, few frames.
defaults:
  - default
  - _self_

calibration:
  source: room
  frames: 3
  voxel_size: 0.25
  steps: 20
validation:
  source: room
  sequences: 1
  frames: 3
  voxel_size: 0.25
