# Multi-GPU data parallel (one process per GPU, gradients all-reduced, BN synced).
defaults:
  - default

strategy: ddp
accelerator: gpu
devices: 4
num_nodes: 1
sync_batchnorm: true
