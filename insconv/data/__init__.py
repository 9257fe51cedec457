"""Data, by stage: ``synth`` (furnished rooms -> RGB-D frames -> a ScanNet-layout data set),
``datasets`` (file formats and the ScanNet / SceneNN readers), ``recon`` (TSDF reconstruction
and its change sets), ``train`` (training groups, augmentation, batches, the LightningDataModule).
Shared by all stages: ``scene`` (the scene and frame types), ``labels`` (the ScanNet-20 label
set) and ``cache`` (the preprocessed scene cache every reader writes and training reads).

Importing a package imports nothing heavy; only ``insconv.data.train.datamodule`` imports
Lightning."""
