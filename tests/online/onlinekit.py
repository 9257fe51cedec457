"""Test helpers for the online pipeline: a tiny room written in the ScanNet layout, a tiny net."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from data.roomkit import tiny_room, tiny_sequence

from insconv.data.datasets.scannet_write import (
    write_scannet_frames,
    write_scannet_mesh,
    write_split,
)
from insconv.data.recon.tsdf import MeshLabeler, ReconstructionConfig
from insconv.models import InsConvNet
from insconv.online.clustering import InstanceClusterer
from insconv.online.runner import SequenceInput

SCENE = "scene0000_00"
VOXEL = 0.1


def tiny_model(seed: int = 0) -> InsConvNet:
    """A small randomly initialised network (mechanics only)."""
    torch.manual_seed(seed)
    return InsConvNet(in_channels=3, m=4, levels=3, reps=1, embed_dim=4)


def write_image2d_artifact(path: Path, seed: int = 0) -> Path:
    """An exported artifact of a random network with the image2d input (colour + image features),
    carrying a random 2D network (tag ``abc123``, fill radius 1)."""
    from insconv.data.scene import IMAGE2D_CHANNELS
    from insconv.image import ImageSegNet
    from insconv.image.scene_features import ImageFeatures
    from insconv.incremental.artifact import write_artifact

    torch.manual_seed(seed)
    image = ImageSegNet(width=4, depth=2).eval()
    path.mkdir(parents=True)
    record = ImageFeatures(image, "abc123", fill_radius=1).record()
    write_artifact(path, InsConvNet(in_channels=3 + IMAGE2D_CHANNELS, m=4, levels=3, reps=1, embed_dim=4), {},
                   {"mode": "ins_np", "up_rule": "restrict"},
                   inputs={"features": ["color", "image2d"], "image2d": record}, image2d=image)  # fmt: skip
    return path


def tiny_recon(**kw) -> ReconstructionConfig:
    return ReconstructionConfig(voxel_size=VOXEL, **kw)


def tiny_clusterer() -> InstanceClusterer:
    return InstanceClusterer(embed_threshold=1.0, min_size=3)


def tiny_input(n: int = 8, width: int = 80, height: int = 60) -> SequenceInput:
    """The tiny room as an in-memory sequence with ground-truth label transfer."""
    room = tiny_room(0)
    seq = tiny_sequence(room, n=n, width=width, height=height)
    lab = MeshLabeler(room.vertices, room.faces, room.face_semantic, room.face_instance, tolerance=0.15)
    return SequenceInput(room.name, seq, lab, room.vertices)


def write_tiny_dataset(root: Path, n: int = 8, width: int = 80, height: int = 60) -> Path:
    """``root`` in the ScanNet v2 layout with one scene and a ``val`` split; returns the scan dir."""
    room = tiny_room(0)
    seq = tiny_sequence(room, n=n, width=width, height=height)
    d = Path(root) / "scans" / SCENE
    write_scannet_mesh(d, room)
    write_scannet_frames(d, seq.intrinsic, width, height, iter(seq))
    write_split(root, "val", [SCENE])
    return d


def labelled_fraction(gt: np.ndarray) -> float:
    return float((gt != -100).mean()) if len(gt) else 0.0
