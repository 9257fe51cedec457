"""The pixels each frame of a scan brings something new: those whose voxel the frame's TSDF
change set adds or changes when the scan's frames are integrated in order (what the online
pipeline's ``image2d_pixels=new`` computes), cached per scan for training the sparse 2D network
on such pixel sets (``data.pixel_masks``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from insconv.data.recon.tsdf import ReconstructionConfig, TSDFReconstructor
from insconv.data.scene import FrameSequence
from insconv.image.projection import backproject_pixels, hits_among


def new_pixel_masks(sequence: FrameSequence, config: ReconstructionConfig, changed: bool = True) -> np.ndarray:
    """bool [F, H, W]: per frame, the pixels whose voxel its change set adds (``changed``: or
    changes). A frame that cannot be read gets no pixels and a :class:`SkippedFrameWarning`."""
    recon = TSDFReconstructor(config)
    out = np.zeros((len(sequence), sequence.height, sequence.width), dtype=bool)
    for i in range(len(sequence)):
        item = sequence.read(i)
        if item is None:
            continue
        pose, fr = item
        cs = recon.integrate(fr.depth, fr.color, sequence.intrinsic, pose)
        pix, grid = backproject_pixels(fr.depth, sequence.intrinsic, pose, config.voxel_size, config.depth_min,
                                       config.depth_max)  # fmt: skip
        keep = hits_among(grid, torch.from_numpy(cs.grid if changed else cs.grid[cs.is_new]))
        out[i].reshape(-1)[pix[keep].numpy()] = True
    return out


class PixelMasks:
    """New-pixel masks of scans, computed once and kept under ``cache_dir/pixel_masks/``.

    Args:
        cache_dir: where the masks live (one ``<scene>_<tag>.npz`` of packed bits per scan).
        voxel_size: the reconstruction's grid spacing, metres (the online pipeline's).
        changed: also the pixels of changed voxels (``image2d_pixels=new``), not only of new ones.
    """

    def __init__(self, cache_dir: str | Path, voxel_size: float = 0.05, changed: bool = True) -> None:
        if not voxel_size > 0:
            raise ValueError(f"pixel_masks: voxel_size must be > 0, got {voxel_size}")
        self.dir = Path(cache_dir) / "pixel_masks"
        self.config = ReconstructionConfig(voxel_size=float(voxel_size))
        self.changed = bool(changed)
        self.tag = f"{round(1000 * voxel_size)}mm" + ("" if changed else "_new")
        self._loaded: dict[str, np.ndarray] = {}

    def path(self, name: str) -> Path:
        return self.dir / f"{name}_{self.tag}.npz"

    def ensure(self, sequences: Iterable[FrameSequence], progress: bool = True) -> int:
        """Compute the masks of the sequences that have none yet; returns how many were computed."""
        todo = [s for s in sequences if not self.path(s.name).is_file()]
        self.dir.mkdir(parents=True, exist_ok=True)
        for seq in tqdm(todo, desc=f"new-pixel masks ({self.tag})", unit="scan", disable=not (progress and todo)):
            masks = new_pixel_masks(seq, self.config, self.changed)
            tmp = self.path(seq.name).with_suffix(".tmp.npz")
            np.savez_compressed(tmp, bits=np.packbits(masks.reshape(-1)), shape=np.array(masks.shape))
            tmp.replace(self.path(seq.name))
        return len(todo)

    def mask(self, name: str, index: int) -> np.ndarray:
        """bool [H, W] of frame ``index`` of scan ``name`` (ValueError naming the file when it is missing)."""
        if name not in self._loaded:
            p = self.path(name)
            if not p.is_file():
                raise ValueError(f"{p}: missing file (new-pixel masks of scene {name!r}; prepare_data computes them)")
            with np.load(p) as f:
                shape = tuple(int(v) for v in f["shape"])
                self._loaded[name] = np.unpackbits(f["bits"], count=int(np.prod(shape))).reshape(shape).astype(bool)
        masks = self._loaded[name]
        if not 0 <= index < masks.shape[0]:
            raise ValueError(f"{self.path(name)}: no frame {index} (the masks have {masks.shape[0]})")
        return masks[index]
