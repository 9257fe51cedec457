"""Image features of reconstructed scenes: the 2D network's class probabilities of every frame,
back-projected onto the voxels and aggregated over the frames of each completeness prefix, so a
partial scene carries what an online system would have seen at that point of the trajectory.

Written into the scene cache beside each level's voxels (:func:`insconv.data.cache.write_image_features`,
``Scene.image2d``), keyed by a tag of the 2D checkpoint so features of two networks never mix.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from insconv.data.cache import CacheParams, SceneCache, level_tag, write_image_features
from insconv.data.datasets.scannet import scan_frames
from insconv.data.scene import IMAGE2D_CHANNELS, FrameSequence
from insconv.image.network import IMAGE_NET_KEYS, ImageSegNet
from insconv.image.new_pixels import logits_at
from insconv.image.projection import ViewAggregate, backproject_pixels, hits_among
from insconv.image.sparse_network import IMAGE_NETWORKS, SparsePixelNet, network_kind
from insconv.incremental.artifact import FILES, ArtifactError, check_positive_ints, check_state_dict, read_inputs


class ImageFeatures:
    """Computes and caches the image features of a 2D network.

    Args:
        net: the trained 2D network (its ``num_classes`` must give ``IMAGE2D_CHANNELS``): dense
            (:class:`ImageSegNet`) or SCN's sparse form (:class:`SparsePixelNet`: a frame's pixels
            are one pixel set; on part of a frame it sees only that part).
        checkpoint_tag: short name of its checkpoint.
        frame_step: use every k-th frame of the reconstruction's frames.
        fill_radius: a voxel no pixel hit takes the aggregate of the hit voxels within this many
            voxels (:meth:`ViewAggregate.query`; 0: zeros).

    ``tag`` (the cache file key) is the checkpoint tag, plus ``_step<k>`` for ``frame_step`` k > 1
    and ``_fill<r>`` for ``fill_radius`` r > 0.
        batch_size: frames per forward pass. device: where the network runs.
        checkpoint: the file the network came from (recorded, not read).
    """

    def __init__(self, net: ImageSegNet | SparsePixelNet, checkpoint_tag: str, frame_step: int = 1, batch_size: int = 8,
                 device: str = "cpu", fill_radius: int = 0, checkpoint: str | None = None) -> None:  # fmt: skip
        if 2 * net.num_classes + 1 != IMAGE2D_CHANNELS:
            raise ValueError(f"2D network {checkpoint_tag}: {net.num_classes} classes, but the 3D input needs "
                             f"{(IMAGE2D_CHANNELS - 1) // 2} (data.image2d)")  # fmt: skip
        if net.in_channels != 3:
            raise ValueError(f"2D network {checkpoint_tag}: takes {net.in_channels} input channels, the frames give 3 "
                             "(RGB)")  # fmt: skip
        if frame_step < 1 or batch_size < 1 or fill_radius < 0:
            raise ValueError("image2d: frame_step and batch_size must be >= 1, fill_radius >= 0")
        self.device = torch.device(device)
        self.kind = network_kind(net)
        self.net = net.to(self.device).eval()
        self.frame_step, self.batch_size, self.fill_radius = int(frame_step), int(batch_size), int(fill_radius)
        self.checkpoint_tag, self.checkpoint = str(checkpoint_tag), checkpoint
        self.tag = (str(checkpoint_tag) + (f"_step{self.frame_step}" if self.frame_step > 1 else "")
                    + (f"_fill{self.fill_radius}" if self.fill_radius else ""))  # fmt: skip

    def record(self) -> dict:
        """What a 3D network trained or exported with these features records of them (plain JSON
        values: ``network`` config, ``kind``, ``checkpoint_tag``, ``checkpoint``, ``frame_step``,
        ``fill_radius``)."""
        return {"network": dict(self.net.config), "kind": self.kind, "checkpoint_tag": self.checkpoint_tag,
                "checkpoint": self.checkpoint, "frame_step": self.frame_step, "fill_radius": self.fill_radius}

    @classmethod
    def from_record(cls, record: dict, state: dict[str, torch.Tensor], where: str, device: str = "cpu",
                    batch_size: int = 8) -> ImageFeatures:  # fmt: skip
        """The features of :meth:`record` with the 2D network's weights ``state`` (``ArtifactError``
        naming ``where`` for a record or state dict that does not fit)."""
        if not isinstance(record, dict):
            raise ArtifactError(f"{where}: the image2d record must be a mapping, got {type(record).__name__}")
        kind = record.get("kind", "dense")
        if kind not in IMAGE_NETWORKS:
            raise ArtifactError(f"{where}: image2d network kind {kind!r} not one of {sorted(IMAGE_NETWORKS)}")
        net = IMAGE_NETWORKS[kind](**check_positive_ints(record.get("network"), IMAGE_NET_KEYS, where,
                                                         "image2d network"))  # fmt: skip
        check_state_dict(net, state, where)
        net.load_state_dict(state)
        try:
            return cls(net.eval(), str(record["checkpoint_tag"]), int(record["frame_step"]), batch_size, device,
                       int(record["fill_radius"]), record.get("checkpoint"))  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise ArtifactError(f"{where}: bad image2d record {record} ({e})") from e

    @torch.no_grad()
    def probabilities(self, colors: list[np.ndarray]) -> torch.Tensor:
        """float32 [B, num_classes, H, W] class probabilities of uint8 [H, W, 3] frames of one size."""
        x = torch.from_numpy(np.stack(colors)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
        if self.kind == "dense":
            return torch.softmax(self.net(x), 1)
        b, _, h, w = x.shape
        logits = self.net.image_logits(x, torch.ones(b, h, w, dtype=torch.bool, device=self.device))
        return torch.softmax(logits, 1).reshape(b, h, w, -1).permute(0, 3, 1, 2)

    def views(self, voxel_size: float, depth_min: float, depth_max: float) -> FrameViews:
        """An empty :class:`FrameViews` of these features on a reconstruction's grid and depth range."""
        return FrameViews(self, voxel_size, depth_min, depth_max)

    @torch.no_grad()
    def probabilities_at(self, color: np.ndarray, pixels: Tensor) -> Tensor:
        """float32 [P, num_classes] class probabilities at the flat pixels ``v * W + u`` (int64 [P],
        ascending) of a uint8 [H, W, 3] frame: the dense network's there, from their receptive field
        only (:func:`logits_at`), or the sparse form's of those pixels as one set."""
        image = torch.from_numpy(np.ascontiguousarray(color)).to(self.device).permute(2, 0, 1).float() / 255.0
        mask = torch.zeros(image.shape[1] * image.shape[2], dtype=torch.bool, device=self.device)
        mask[pixels] = True
        mask = mask.reshape(image.shape[1:])
        if self.kind == "dense":
            return torch.softmax(logits_at(self.net, image, mask).logits, 1)
        if not bool(mask.any()):
            return image.new_zeros(0, self.net.num_classes)
        return torch.softmax(self.net.image_logits(image[None], mask[None]), 1)

    def scene_levels(self, sequence: FrameSequence, prefix: dict[float, int], grids: dict[float, np.ndarray],
                     voxel_size: float, depth_min: float, depth_max: float) -> dict[float, np.ndarray]:  # fmt: skip
        """Image features float16 [M, IMAGE2D_CHANNELS] of each level's voxels ``grids[level]``
        (int [M, 3]), aggregated over every ``frame_step``-th of the first ``prefix[level]`` frames.

        A frame that cannot be read is skipped with a :class:`SkippedFrameWarning` naming it.
        """
        views = self.views(voxel_size, depth_min, depth_max)
        at: dict[int, list[float]] = {}
        for lv, n in prefix.items():
            at.setdefault(int(n), []).append(lv)
        out: dict[float, np.ndarray] = {}
        frames = [i for i in range(0, len(sequence), self.frame_step)]
        pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # colour, depth, pose

        def flush() -> None:
            if pending:
                views.add([c for c, _, _ in pending], [d for _, d, _ in pending], [p for _, _, p in pending],
                          sequence.intrinsic)  # fmt: skip
            pending.clear()

        def query(upto: int) -> None:  # levels whose prefix ends before frame ``upto``
            for n in sorted(k for k in at if k <= upto):
                for lv in at.pop(n):
                    g = torch.from_numpy(np.ascontiguousarray(grids[lv], dtype=np.int32))
                    out[lv] = views.query(g).numpy().astype(np.float16)

        for i in frames:
            if any(n <= i for n in at):  # a prefix ends before this frame: aggregate what came before
                flush()
                query(i)
            item = sequence.read(i)
            if item is None:
                continue
            pose, fr = item
            pending.append((fr.color, fr.depth, pose))
            if len(pending) == self.batch_size:
                flush()
        flush()
        query(len(sequence))
        missing = sorted(set(grids) - set(out))
        if missing:
            raise ValueError(f"sequence {sequence.name!r}: no prefix length for levels {missing}")
        return out

    def ensure(self, cache_root: str | Path, names: Iterable[str], scan_dir: Callable[[str], Path],
               progress: bool = True) -> int:  # fmt: skip
        """Compute the missing image features of cached scenes ``names`` from their frames
        (``scan_dir(name)``: the scan folder, ScanNet layout or ``.sens``). Returns how many scenes
        were computed."""
        cache = SceneCache(cache_root)
        todo = [n for n in names if not cache.has_image_features(n, self.tag)]
        it = tqdm(todo, desc=f"image features ({self.tag})", unit="scene") if progress and todo else todo
        for name in it:
            meta = cache.meta(name)
            params = CacheParams(**meta["params"])
            d = scan_dir(name)
            seq = scan_frames(d, frame_step=params.frame_step, max_frames=params.max_frames)
            if seq is None:
                raise ValueError(f"{d}: no frames for the image features of scene {name!r} (data.image2d needs "
                                 "the scans' RGB-D frames)")  # fmt: skip
            levels = cache.levels(name)
            prefix = {lv: int(meta["stats"]["prefix"][level_tag(lv)]) for lv in levels}
            grids = {lv: cache.partial(name, lv).grid for lv in levels}
            rc = params.recon_config()
            feats = self.scene_levels(seq, prefix, grids, params.voxel_size, rc.depth_min, rc.depth_max)
            for lv, f in feats.items():
                write_image_features(Path(cache_root) / name, lv, self.tag, f)
        return len(todo)


def load_image_features(artifact: str | Path, device: str = "cpu", batch_size: int = 8,
                        inputs: tuple[dict, dict[str, Tensor] | None] | None = None
                        ) -> ImageFeatures | None:  # fmt: skip
    """The image features of an exported artifact's ``image2d`` input (None: it has none), with
    neither Lightning nor Hydra; ``inputs``: what :func:`read_inputs` gave for it, if read already.
    Raises :class:`~insconv.incremental.artifact.ArtifactError`."""
    inputs, state = read_inputs(artifact) if inputs is None else inputs
    if state is None:
        return None
    return ImageFeatures.from_record(inputs["image2d"], state, str(Path(artifact) / FILES["image2d"]), device,
                                     batch_size)  # fmt: skip


class FrameViews:
    """The image features of a growing reconstruction: each frame's class probabilities added to
    the voxels its pixels hit (:class:`~insconv.image.projection.ViewAggregate` on the
    features' device), read per voxel as the 3D input's ``image2d`` channels.

    Args:
        features: the 2D network and its settings (``fill_radius`` of :meth:`query`).
        voxel_size, depth_min, depth_max: the reconstruction's grid spacing and valid depth, metres.
    """

    def __init__(self, features: ImageFeatures, voxel_size: float, depth_min: float, depth_max: float) -> None:
        self.features = features
        self.voxel_size, self.depth_min, self.depth_max = float(voxel_size), float(depth_min), float(depth_max)
        self.aggregate = ViewAggregate(features.net.num_classes, features.device)
        self.pixels = 0

    @property
    def nbytes(self) -> int:
        return self.aggregate.nbytes

    def add(self, colors: list[np.ndarray], depths: list[np.ndarray], poses: list[np.ndarray],
            intrinsic: np.ndarray, wanted: list[np.ndarray] | None = None) -> Tensor:  # fmt: skip
        """Add frames of one size (colour uint8 [H, W, 3], depth float [H, W] m, pose [4, 4]
        camera-to-world; ``intrinsic`` [3, 3]); the voxels they touched, int32 [U, 3] on the CPU
        (in order of the frames; a voxel touched twice is listed twice).

        wanted: None: every pixel (one forward pass for all frames); else per frame the voxels
        (int [K, 3]) whose pixels count: only those pixels' outputs are computed
        (:func:`~insconv.image.new_pixels.logits_at`, exact) and added. :attr:`pixels` counts
        the pixels computed.
        """
        geometry = []
        for depth, pose in zip(depths, poses):
            d = torch.from_numpy(np.asarray(depth, np.float32)).to(self.features.device)
            geometry.append(backproject_pixels(d, intrinsic, pose, self.voxel_size, self.depth_min, self.depth_max))
        if wanted is None:
            probs = self.features.probabilities([np.ascontiguousarray(c) for c in colors])
            values = [p.reshape(p.shape[0], -1)[:, pix].T for p, (pix, _) in zip(probs, geometry)]
            self.pixels = int(probs[0, 0].numel()) * len(colors)
        else:
            values, self.pixels = [], 0
            for i, (color, want) in enumerate(zip(colors, wanted)):
                pix, grid = geometry[i]
                keep = hits_among(grid, want)
                geometry[i] = (pix[keep], grid[keep])
                values.append(self.features.probabilities_at(color, pix[keep]))
                self.pixels += int(keep.sum())
        touched = [self.aggregate.add(grid, v).cpu() for (pix, grid), v in zip(geometry, values) if pix.numel()]
        return torch.cat(touched) if touched else torch.zeros(0, 3, dtype=torch.int32)

    def query(self, grid: Tensor) -> Tensor:
        """Image features float32 [M, IMAGE2D_CHANNELS] (CPU) of the voxels int [M, 3]."""
        return self.aggregate.query(grid.to(self.aggregate.device), self.features.fill_radius).cpu()
