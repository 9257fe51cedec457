# Multi-GPU data parallel (one process per GPU, gradients all-reduced, BatchNorm statistics over
# all GPUs: SparseBatchNormSync; Lightning's sync_batchnorm would swap in torch's SyncBatchNorm,
# which does not take sparse tensors).
defaults:
  - default

strategy: ddp
accelerator: gpu
devices: 4
num_nodes: 1
plugins:
  - _target_: insconv.lit.layer_sync.SparseBatchNormSync
