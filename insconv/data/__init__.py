"""Data: scene types, synthetic furnished rooms, TSDF reconstruction, ScanNet / SceneNN readers, caches.

Importing this package imports nothing heavy; the LightningDataModule lives in
``insconv.data.datamodule`` (the only data module that imports Lightning)."""
