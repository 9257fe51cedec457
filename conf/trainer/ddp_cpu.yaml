# DDP simulated on CPU: 2 processes (ddp_spawn, gloo). For tests and debugging.
defaults:
  - default

strategy: ddp_spawn
accelerator: cpu
devices: 2
num_nodes: 1
sync_batchnorm: false
