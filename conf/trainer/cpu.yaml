defaults:
  - default

accelerator: cpu
devices: 1
max_epochs: 80            # the main job: 960 steps of 2 groups (~0.8 s each) on 2 cores (one trains, one loads)
check_val_every_n_epoch: 5
