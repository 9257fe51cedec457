# INS-Conv m64: 7 levels, channels 64..448, 2 blocks per level side.
defaults:
  - small
  - _self_

m: 64
levels: 7
reps: 2
