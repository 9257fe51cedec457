# Data parallel over CPU processes on one machine (ddp_spawn, gloo): each process trains on
# data.batch_size / devices groups per step with 1 torch thread (callbacks TorchThreads),
# gradients all-reduced, BatchNorm statistics over all processes (SparseBatchNormSync).
defaults:
  - default

strategy: ddp_spawn
accelerator: cpu
devices: 2
num_nodes: 1
plugins:
  - _target_: insconv.lit.layer_sync.SparseBatchNormSync
