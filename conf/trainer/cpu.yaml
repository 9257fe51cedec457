defaults:
  - default

accelerator: cpu
devices: 1
max_epochs: 80            # the main job: about 1900 steps of ~0.45 s on 2 cores (one trains, one loads)
check_val_every_n_epoch: 5
