"""Labelled RGB frames for the 2D network: the dataset of (image, per-pixel label) pairs of posed
frame sequences, its augmentation and collate.

Randomness is keyed as for groups (:mod:`insconv.data.train.dataset`): the sampler yields
``(index, epoch)`` and a frame's crop, flip and colour jitter come from
``np.random.default_rng([seed, epoch, index])``, so a resumed run sees the same batches.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from insconv.data.labels import IGNORE_INDEX
from insconv.data.scene import FrameSequence, SkippedFrameWarning, frame_label
from insconv.data.train.transforms import GroupTransform, sample_color_jitter


@dataclass(frozen=True)
class FrameAugment:
    """Augmentation of training frames.

    flip: probability of mirroring left-right. crop: (height, width) of a random crop (None: the
    whole frame; a frame smaller than it is an error). brightness, contrast, color_gain: colour
    jitter as for 3D groups (:class:`insconv.data.train.transforms.AugmentConfig`).
    """

    flip: float = 0.5
    crop: tuple[int, int] | None = None
    brightness: float = 0.05
    contrast: float = 0.1
    color_gain: float = 0.03

    def __post_init__(self) -> None:
        if not 0 <= self.flip <= 1:
            raise ValueError(f"augment: field 'flip' must be a probability, got {self.flip}")
        if self.crop is not None and (len(self.crop) != 2 or min(self.crop) < 1):
            raise ValueError(f"augment: field 'crop' must be [height, width] >= 1, got {self.crop}")
        for name in ("brightness", "contrast", "color_gain"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"augment: field '{name}' must be >= 0")

    @classmethod
    def from_dict(cls, d: dict | None) -> FrameAugment | None:
        """None / ``{"enabled": False}`` -> None (no augmentation), else the config."""
        if d is None:
            return None
        d = dict(d)
        if not d.pop("enabled", True):
            return None
        if d.get("crop") is not None:
            d["crop"] = tuple(int(v) for v in d["crop"])
        return cls(**d)


@dataclass
class FrameBatch:
    """image float32 [B, 3, H, W] RGB in [0, 1]; semantic int64 [B, H, W] (ScanNet-20, -100 ignore);
    mask bool [B, H, W]: the pixels each frame brings new (with ``data.pixel_masks``, else None)."""

    image: Tensor
    semantic: Tensor
    mask: Tensor | None = None

    def to(self, device: torch.device | str) -> FrameBatch:
        return FrameBatch(self.image.to(device), self.semantic.to(device),
                          None if self.mask is None else self.mask.to(device))  # fmt: skip

    def __len__(self) -> int:
        return int(self.image.shape[0])


def augment_frame(color: np.ndarray, semantic: np.ndarray, cfg: FrameAugment, rng: np.random.Generator,
                  mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:  # fmt: skip
    """Crop, flip and jitter one frame: color uint8 [H, W, 3], semantic int64 [H, W], mask bool
    [H, W] or None -> float32 colours in 0..255, labels and mask of the crop size."""
    h, w = semantic.shape
    if cfg.crop is not None:
        ch, cw = cfg.crop
        if ch > h or cw > w:
            raise ValueError(f"augment: crop {ch}x{cw} (height x width) is larger than the frame {h}x{w}")
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        color, semantic = color[y0: y0 + ch, x0: x0 + cw], semantic[y0: y0 + ch, x0: x0 + cw]
        mask = None if mask is None else mask[y0: y0 + ch, x0: x0 + cw]
    if rng.random() < cfg.flip:
        color, semantic = color[:, ::-1], semantic[:, ::-1]
        mask = None if mask is None else mask[:, ::-1]
    contrast, shift = sample_color_jitter(cfg.brightness, cfg.contrast, cfg.color_gain, rng)
    jitter = GroupTransform(contrast=contrast, shift=shift)
    out = jitter.colors(color.reshape(-1, 3)).reshape(color.shape)
    return out, np.ascontiguousarray(semantic), None if mask is None else np.ascontiguousarray(mask)


class FrameDataset(Dataset):
    """Every ``frame_step``-th frame of labelled sequences.

    Items are ``(image float32 [3, H, W] in [0, 1], semantic int64 [H, W], mask bool [H, W] | None)``.
    A frame that cannot be read is skipped with a :class:`SkippedFrameWarning` naming it: its item
    is a black image whose pixels are all ``ignore`` (no loss, no metric).

    Args:
        sequences: frame readers with per-pixel labels (``has_labels``; others are refused).
        frame_step: keep every k-th frame of each sequence.
        train: augment (``augment``) with randomness keyed by (seed, epoch, index).
        masks: the pixels each frame brings new (an object with ``mask(scene, frame) -> bool [H, W]``,
            :class:`insconv.image.pixel_masks.PixelMasks`); None: items carry no mask.
    """

    def __init__(self, sequences: Sequence[FrameSequence], frame_step: int = 1, train: bool = True,
                 seed: int = 0, augment: FrameAugment | None = None, masks: Any = None) -> None:  # fmt: skip
        if frame_step < 1:
            raise ValueError(f"FrameDataset: frame_step must be >= 1, got {frame_step}")
        unlabelled = [s.name for s in sequences if not s.has_labels]
        if unlabelled:
            raise ValueError(f"FrameDataset: sequences without per-pixel labels (label-filt/): {unlabelled[:5]}")
        self.sequences = list(sequences)
        self.items = [(s, i) for s, seq in enumerate(self.sequences) for i in range(0, len(seq), frame_step)]
        self.train, self.seed, self.augment, self.masks = bool(train), int(seed), augment, masks

    def __len__(self) -> int:
        return len(self.items)

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(color uint8 [H, W, 3], semantic int64 [H, W]) of item ``index``, unaugmented."""
        s, i = self.items[index]
        seq = self.sequences[s]
        try:
            fr = seq.frame(i)
        except (ValueError, OSError) as e:
            where = frame_label(seq.name, i, seq.frame_id(i))
            warnings.warn(f"skipping {where}: {e}", SkippedFrameWarning, stacklevel=2)
            return (np.zeros((seq.height, seq.width, 3), np.uint8),
                    np.full((seq.height, seq.width), IGNORE_INDEX, np.int64))  # fmt: skip
        return fr.color, fr.semantic

    def __getitem__(self, key: int | tuple[int, int]) -> tuple[Tensor, Tensor, Tensor | None]:
        index, epoch = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (int(key), 0)
        if not 0 <= index < len(self.items):
            raise IndexError(f"FrameDataset: index {index} out of range 0..{len(self.items) - 1}")
        color, semantic = self.read(index)
        s, i = self.items[index]
        mask = None if self.masks is None else self.masks.mask(self.sequences[s].name, i)
        if self.train and self.augment is not None:
            rng = np.random.default_rng([self.seed, epoch, index])
            color, semantic, mask = augment_frame(color, semantic, self.augment, rng, mask)
        image = torch.from_numpy(np.ascontiguousarray(color, dtype=np.float32)).permute(2, 0, 1) / 255.0
        return (image.contiguous(), torch.from_numpy(np.ascontiguousarray(semantic, dtype=np.int64)),
                None if mask is None else torch.from_numpy(np.ascontiguousarray(mask)))  # fmt: skip

    def class_counts(self, num_classes: int, every: int = 10) -> list[int]:
        """Labelled pixels per class ``[num_classes]`` over every ``every``-th item."""
        counts = np.zeros(num_classes, np.int64)
        for index in range(0, len(self.items), max(1, every)):
            y = self.read(index)[1]
            y = y[(y >= 0) & (y < num_classes)]
            counts += np.bincount(y, minlength=num_classes)
        return counts.tolist()


def collate_frames(items: Sequence[tuple[Tensor, Tensor, Tensor | None]]) -> FrameBatch:
    """Stack items of one size into a :class:`FrameBatch` (ValueError naming the sizes otherwise)."""
    sizes = sorted({tuple(item[0].shape[-2:]) for item in items})
    if len(sizes) > 1:
        raise ValueError(f"collate_frames: frames of different sizes {sizes} in one batch; set "
                         f"data.augment.crop or use sequences of one image size")  # fmt: skip
    masks = [item[2] for item in items]
    return FrameBatch(torch.stack([item[0] for item in items]), torch.stack([item[1] for item in items]),
                      None if any(m is None for m in masks) else torch.stack(masks))  # fmt: skip
