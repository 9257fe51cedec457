"""Training data: groups (a complete scene + partial scenes on one voxel grid), their
augmentation, the epoch-aware dataset and sampler, batching and the LightningDataModule."""
