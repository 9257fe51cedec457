"""LightningDataModules: training groups for the synthetic set, ScanNet or SceneNN
(:class:`InsConvDataModule`), and labelled RGB frames for the 2D network (:class:`FrameDataModule`).

Groups of all three data sets are read from the preprocessed scene cache
(:mod:`insconv.data.cache`): one folder per scene with the mesh-vertex arrays and the
reconstructed partial scenes per completeness level; frames from the scan folders themselves.
``prepare_data`` builds what is missing -- the embedded synthetic set
(``insconv.data.synth.build.ensure_default_dataset``) or the cache of a raw ScanNet / SceneNN
root -- on one process. Splits are per scene: ``scannetv2_<split>.txt`` files when present,
else a deterministic hash split of the scene names (``val_fraction``).

The only module of ``insconv.data`` that imports Lightning.
"""

from __future__ import annotations

import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader

from insconv.data.cache import CacheParams, SceneCache
from insconv.data.datasets import scenenn
from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.datasets.scannet_prepare import preprocess_scannet
from insconv.data.labels import NUM_CLASSES
from insconv.data.synth.build import DEFAULT_CONFIG, SyntheticConfig, ensure_default_dataset
from insconv.data.train.collate import collate_groups
from insconv.data.train.dataset import GroupDataset, GroupSampler
from insconv.data.train.frames import FrameAugment, FrameDataset, collate_frames
from insconv.data.train.groups import CachedSource, CompletenessSampler, GroupBuilder
from insconv.data.train.transforms import AugmentConfig

DATASETS = ("synthetic", "scannet", "scenenn")


def read_split(path: Path) -> list[str]:
    """Scene names of a split file (one per line, blank lines and '#' comments skipped)."""
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise ValueError(f"{path}: cannot read split file ({e})") from None
    return [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


def hash_split(names: Sequence[str], val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic per-scene split: a scene is in val when crc32(name) falls below the
    fraction (independent of the other names, so adding scenes never moves one)."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction: must lie in [0, 1), got {val_fraction}")
    val = [n for n in names if zlib.crc32(n.encode()) / 2**32 < val_fraction]
    if not val and names and val_fraction > 0:
        val = [min(names, key=lambda n: zlib.crc32(n.encode()))]
    train = [n for n in names if n not in set(val)]
    return train, val


def resolve_splits(available: Sequence[str], split_dir: Path, train_split: str, val_split: str,
                   val_fraction: float, max_scenes: int | None, where: str) -> tuple[list[str], list[str]]:  # fmt: skip
    """(train, val) names among ``available``: from ``split_dir/scannetv2_<split>.txt`` when both
    files exist (names not available are skipped with a warning naming ``where``), else
    :func:`hash_split`; at most ``max_scenes`` each; ValueError when train is empty."""
    files = [split_dir / f"scannetv2_{s}.txt" for s in (train_split, val_split)]
    if all(f.is_file() for f in files):
        have = set(available)
        out = []
        for f in files:
            names = read_split(f)
            missing = [n for n in names if n not in have]
            if missing:
                warnings.warn(f"{f}: {len(missing)} scenes not in {where}, skipped (e.g. {missing[:3]})",
                              stacklevel=3)  # fmt: skip
            out.append([n for n in names if n in have])
        train, val = out
    else:
        train, val = hash_split(list(available), val_fraction)
    if set(train) & set(val):
        raise ValueError(f"splits {train_split!r} and {val_split!r} share scenes")
    if max_scenes is not None:
        train, val = train[:max_scenes], val[:max_scenes]
    if not train:
        raise ValueError(f"{where}: split {train_split!r} has no scene")
    return train, val


def process_world(dm: LightningDataModule) -> tuple[int, int]:
    """(processes, this one's rank) of the data module's trainer; (1, 0) without one."""
    t = getattr(dm, "trainer", None)
    return (1, 0) if t is None else (int(t.world_size), int(t.global_rank))


def build_synthetic(root: Path, synthetic: dict | None, workers: int) -> None:
    """Build the synthetic set at ``root`` when absent (``synthetic``: SyntheticConfig fields,
    None: the embedded default)."""
    cfg = DEFAULT_CONFIG if synthetic is None else SyntheticConfig(**synthetic)
    ensure_default_dataset(root, cfg, workers=workers)


def _tuples(d: dict) -> dict:
    """Lists (from YAML) -> tuples, as the frozen data-set configs store them."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


class InsConvDataModule(LightningDataModule):
    """Groups (complete + K partial scenes) for training and validation.

    Args:
        dataset: synthetic | scannet | scenenn.
        root: data set root; the synthetic set is built here when absent.
        cache_dir: scene cache (default ``<root>/cache`` when it exists, else ``root``).
        raw_root: ScanNet / SceneNN layout to preprocess into ``cache_dir`` when it is empty.
        split_dir: folder of ``scannetv2_<split>.txt`` (default ``raw_root`` or ``root``).
        train_split, val_split: split names; val_fraction: hash split when no split file.
        voxel_size, features, num_partial, completeness, augment, max_voxels, partial_source:
            see :class:`insconv.data.train.groups.GroupBuilder` (dicts for the nested configs;
            ``augment: null`` or ``enabled: false`` turns augmentation off).
        val_levels: completeness levels of the validation partial scenes (default evenly
            spaced); val_max_voxels: crop validation groups (default: full scenes).
        batch_size: groups per optimizer step over all processes (each of W data-parallel
            processes loads ``batch_size / W``, so a recipe means the same on any number of
            them); val_batch_size: groups per validation batch in each process. num_workers, pin_memory,
            persistent_workers: DataLoader settings. seed: data randomness.
        max_scenes: use at most this many scenes per split (quick runs).
        synthetic: ``SyntheticConfig`` fields of the synthetic set to build (None: the
            embedded default, 24 train / 6 val rooms at 5 cm); build_workers: its processes.
        image2d: the 2D network's image features for the ``image2d`` input (an object with
            ``tag`` and ``ensure(cache_dir, names, scan_dir)``, built from ``data.image2d`` by
            :func:`insconv.lit.checkpoint.image_features`); prepare_data computes missing ones.
    """

    def __init__(
        self,
        dataset: str = "synthetic",
        root: str = "data/synthetic",
        cache_dir: str | None = None,
        raw_root: str | None = None,
        split_dir: str | None = None,
        train_split: str = "train",
        val_split: str = "val",
        val_fraction: float = 0.2,
        voxel_size: float = 0.05,
        features: Sequence[str] = ("color",),
        num_partial: int = 2,
        completeness: dict | None = None,
        augment: dict | None = None,
        max_voxels: int | None = None,
        partial_source: str = "auto",
        val_levels: Sequence[float] | None = None,
        val_max_voxels: int | None = None,
        batch_size: int = 1,
        val_batch_size: int = 1,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        seed: int = 0,
        max_scenes: int | None = None,
        synthetic: dict | None = None,
        build_workers: int = 2,
        image2d: Any = None,
    ) -> None:
        super().__init__()
        if dataset not in DATASETS:
            raise ValueError(f"dataset: must be one of {DATASETS}, got {dataset!r}")
        if ("image2d" in features) != (image2d is not None):
            raise ValueError("data.features lists 'image2d' but data.image2d (the 2D network) is not set"
                             if image2d is None else  # fmt: skip
                             "data.image2d is set but data.features does not list 'image2d'")
        if image2d is not None and dataset == "scenenn":
            raise ValueError("data.image2d: image features are computed from ScanNet-layout scans (synthetic | "
                             "scannet), not SceneNN")  # fmt: skip
        self.image2d = image2d
        if batch_size < 1 or val_batch_size < 1:
            raise ValueError("batch_size / val_batch_size: must be >= 1")
        self.dataset = dataset
        self.root = Path(root)
        self._cache_dir = None if cache_dir is None else Path(cache_dir)
        self.raw_root = None if raw_root is None else Path(raw_root)
        self.split_dir = Path(split_dir) if split_dir else (self.raw_root or self.root)
        self.train_split, self.val_split, self.val_fraction = train_split, val_split, float(val_fraction)
        self.builder = GroupBuilder(
            voxel_size=float(voxel_size),
            features=tuple(features),
            num_partial=int(num_partial),
            completeness=CompletenessSampler.from_dict(completeness),
            augment=AugmentConfig.from_dict(augment) if augment is not None else None,
            max_voxels=max_voxels,
            partial_source=partial_source,
        )
        self.val_builder = GroupBuilder(
            voxel_size=float(voxel_size), features=tuple(features), num_partial=int(num_partial),
            augment=None, max_voxels=val_max_voxels, partial_source=partial_source,
        )  # fmt: skip
        self.val_levels = None if val_levels is None else [float(v) for v in val_levels]
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size)
        self.num_workers = int(num_workers)
        self.pin_memory = bool(pin_memory)
        self.persistent_workers = bool(persistent_workers) and self.num_workers > 0
        self.seed = int(seed)
        self.max_scenes = max_scenes
        self.synthetic = None if synthetic is None else _tuples(dict(synthetic))
        self.build_workers = int(build_workers)
        self.train_set: GroupDataset | None = None
        self.val_set: GroupDataset | None = None

    # ------------------------------------------------------------------ paths and splits
    @property
    def in_channels(self) -> int:
        return self.builder.in_channels

    @property
    def cache_dir(self) -> Path:
        if self._cache_dir is not None:
            return self._cache_dir
        return self.root / "cache" if (self.root / "cache").is_dir() else self.root

    def _cached_names(self) -> list[str]:
        return SceneCache(self.cache_dir).names()

    def prepare_data(self) -> None:
        """Build the synthetic set / the cache of a raw root when missing (one process)."""
        if self.dataset == "synthetic":
            build_synthetic(self.root, self.synthetic, self.build_workers)
        elif not self._cached_names():
            self._preprocess()
        if self.image2d is not None:
            scans = ScanNetDataset(self.raw_root or self.root)
            self.image2d.ensure(self.cache_dir, [n for split in self.split_names() for n in split], scans.scan_dir)

    def _preprocess(self) -> None:
        if self.raw_root is None:
            raise ValueError(
                f"{self.cache_dir}: no cached {self.dataset} scenes; set data.raw_root to the raw "
                f"{self.dataset} folder to preprocess it, or point data.cache_dir at a cache"
            )
        params = CacheParams(voxel_size=self.builder.voxel_size)
        if self.dataset == "scannet":
            report = preprocess_scannet(self.raw_root, self.cache_dir, params)
        else:
            report = scenenn.preprocess_scenenn(self.raw_root, self.cache_dir, params)
        if not report.ok:
            warnings.warn(report.summary(), stacklevel=2)

    def split_names(self) -> tuple[list[str], list[str]]:
        """(train, val) scene names present in the cache."""
        cached = self._cached_names()
        if not cached:
            raise ValueError(f"{self.cache_dir}: no cached scenes (run prepare_data / the data CLI first)")
        return resolve_splits(cached, self.split_dir, self.train_split, self.val_split, self.val_fraction,
                              self.max_scenes, f"the cache {self.cache_dir}")  # fmt: skip

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        train, val = self.split_names()
        self.train_set = GroupDataset([self.source(n) for n in train], self.builder, train=True, seed=self.seed)
        self.val_set = GroupDataset([self.source(n) for n in val], self.val_builder, train=False,
                                    seed=self.seed, levels=self.val_levels)  # fmt: skip

    def source(self, name: str) -> CachedSource:
        """The cached scene ``name`` with the inputs this module trains on."""
        return CachedSource(self.cache_dir, name, None if self.image2d is None else self.image2d.tag)

    def class_counts(self, num_classes: int = NUM_CLASSES) -> list[int]:
        """Labelled voxels per class ``[num_classes]`` over the training split's complete scenes."""
        if self.train_set is None:
            self.setup("fit")
        counts = np.zeros(num_classes, np.int64)
        for src in self.train_set.sources:
            y = src.complete().semantic
            y = y[(y >= 0) & (y < num_classes)]
            counts += np.bincount(y, minlength=num_classes)
        return counts.tolist()

    # ------------------------------------------------------------------ loaders
    def _loader(self, ds: GroupDataset, batch_size: int, shuffle: bool, pad: bool) -> DataLoader:
        world, rank = process_world(self)
        sampler = GroupSampler(len(ds), shuffle=shuffle, seed=self.seed, num_replicas=world, rank=rank, pad=pad)
        return DataLoader(
            ds, batch_size=batch_size, sampler=sampler, collate_fn=collate_groups,
            num_workers=self.num_workers, pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers,
        )  # fmt: skip

    def per_process_batch_size(self) -> int:
        """Training groups per batch in each process: ``batch_size`` split over the processes."""
        world = process_world(self)[0]
        if self.batch_size % world:
            raise ValueError(f"data.batch_size={self.batch_size} groups per step cannot be split over {world} "
                             f"processes; use a multiple of {world}")  # fmt: skip
        return self.batch_size // world

    def train_dataloader(self) -> DataLoader:
        if self.train_set is None:
            self.setup("fit")
        return self._loader(self.train_set, self.per_process_batch_size(), shuffle=True, pad=True)

    def val_dataloader(self) -> DataLoader:
        if self.val_set is None:
            self.setup("validate")
        if len(self.val_set) == 0:
            return []
        return self._loader(self.val_set, self.val_batch_size, shuffle=False, pad=False)


class FrameDataModule(LightningDataModule):
    """Labelled RGB frames of a ScanNet-layout root (the synthetic set or real ScanNet's exported
    frames) for the 2D network: every ``frame_step``-th frame of the training scenes, augmented
    crops; every ``val_frame_step``-th frame of the validation scenes, whole.

    Args:
        dataset: synthetic | scannet. root: the data set root (``scans/<scene>/`` with ``color/``,
            ``depth/``, ``pose/``, ``intrinsic/``, ``label-filt/``); the synthetic set is built here
            when absent. split_dir, train_split, val_split, val_fraction, max_scenes: as for
            :class:`InsConvDataModule`. augment: :class:`FrameAugment` fields (``enabled: false``:
            none). batch_size: frames per step; val_batch_size, num_workers, pin_memory,
            persistent_workers: DataLoader settings. seed: data randomness. synthetic,
            build_workers: the synthetic set to build.
        pixel_masks: the pixels each frame brings new, for the sparse 2D network (an object with
            ``ensure(sequences)`` and ``mask(scene, frame)``, built from ``data.pixel_masks``:
            :class:`insconv.image.pixel_masks.PixelMasks`; computed in ``prepare_data``); None: none.
    """

    in_channels = 3

    def __init__(
        self,
        dataset: str = "synthetic",
        root: str = "data/synthetic",
        split_dir: str | None = None,
        train_split: str = "train",
        val_split: str = "val",
        val_fraction: float = 0.2,
        frame_step: int = 1,
        val_frame_step: int = 10,
        augment: dict | None = None,
        batch_size: int = 8,
        val_batch_size: int = 8,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        seed: int = 0,
        max_scenes: int | None = None,
        synthetic: dict | None = None,
        build_workers: int = 2,
        pixel_masks: Any = None,
    ) -> None:
        super().__init__()
        if dataset not in ("synthetic", "scannet"):
            raise ValueError(f"dataset: frames are read from synthetic | scannet roots, got {dataset!r}")
        self.pixel_masks = pixel_masks
        if batch_size < 1 or val_batch_size < 1:
            raise ValueError("batch_size / val_batch_size: must be >= 1")
        self.dataset, self.root = dataset, Path(root)
        self.split_dir = Path(split_dir) if split_dir else self.root
        self.train_split, self.val_split, self.val_fraction = train_split, val_split, float(val_fraction)
        self.frame_step, self.val_frame_step = int(frame_step), int(val_frame_step)
        self.augment = FrameAugment.from_dict(augment)
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size)
        self.num_workers, self.pin_memory = int(num_workers), bool(pin_memory)
        self.persistent_workers = bool(persistent_workers) and self.num_workers > 0
        self.seed, self.max_scenes = int(seed), max_scenes
        self.synthetic = None if synthetic is None else _tuples(dict(synthetic))
        self.build_workers = int(build_workers)
        self.train_set: FrameDataset | None = None
        self.val_set: FrameDataset | None = None

    def prepare_data(self) -> None:
        if self.dataset == "synthetic":
            build_synthetic(self.root, self.synthetic, self.build_workers)
        if self.pixel_masks is not None:
            scans = ScanNetDataset(self.root)
            self.pixel_masks.ensure([scans.frames(n) for split in self.split_names() for n in split])

    def split_names(self) -> tuple[list[str], list[str]]:
        """(train, val) scene names with a scan folder under ``root``."""
        scans = ScanNetDataset(self.root) if self.root.is_dir() else None
        if scans is None or not scans.names:
            raise ValueError(f"{self.root / 'scans'}: no scan folders")
        return resolve_splits(scans.names, self.split_dir, self.train_split, self.val_split, self.val_fraction,
                              self.max_scenes, f"{self.root / 'scans'}")  # fmt: skip

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        scans = ScanNetDataset(self.root)
        train, val = self.split_names()
        self.train_set = FrameDataset([scans.frames(n) for n in train], self.frame_step, train=True, seed=self.seed,
                                      augment=self.augment, masks=self.pixel_masks)  # fmt: skip
        self.val_set = FrameDataset([scans.frames(n) for n in val], self.val_frame_step, train=False, seed=self.seed,
                                    masks=self.pixel_masks)  # fmt: skip

    def class_counts(self, num_classes: int = NUM_CLASSES) -> list[int]:
        """Labelled pixels per class over every 10th training frame."""
        if self.train_set is None:
            self.setup("fit")
        return self.train_set.class_counts(num_classes)

    def _loader(self, ds: FrameDataset, batch_size: int, shuffle: bool, pad: bool) -> DataLoader:
        world, rank = process_world(self)
        sampler = GroupSampler(len(ds), shuffle=shuffle, seed=self.seed, num_replicas=world, rank=rank, pad=pad)
        return DataLoader(ds, batch_size=batch_size, sampler=sampler, collate_fn=collate_frames,
                          num_workers=self.num_workers, pin_memory=self.pin_memory,
                          persistent_workers=self.persistent_workers, drop_last=shuffle)  # fmt: skip

    def train_dataloader(self) -> DataLoader:
        if self.train_set is None:
            self.setup("fit")
        return self._loader(self.train_set, self.batch_size, shuffle=True, pad=True)

    def val_dataloader(self) -> DataLoader:
        if self.val_set is None:
            self.setup("validate")
        return self._loader(self.val_set, self.val_batch_size, shuffle=False, pad=False) if len(self.val_set) else []
