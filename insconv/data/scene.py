"""The labelled point / voxel set (`Scene`) and RGB-D frame sequences (`FrameSequence`).

Conventions: metres, Z up (ScanNet meshes are whatever the scan gives), semantic labels are
ScanNet-20 indices 0..19 with ignore = -100, instance ids are int64 with 0 = no instance.
Camera poses are 4x4 camera-to-world in the OpenCV convention (x right, y down, z forward).
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES

IMAGE2D_CHANNELS = 2 * NUM_CLASSES + 1
"""Per-voxel image feature: mean and max of the 2D network's class probabilities over the pixels
that hit the voxel, and log(1 + number of those pixels)."""


def _check_array(
    owner: str, field: str, value: Any, dtype: np.dtype, shape: tuple[int | None, ...]
) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{owner}: field '{field}' must be a numpy array, got {type(value).__name__}")
    if value.dtype != dtype:
        raise ValueError(f"{owner}: field '{field}' must have dtype {np.dtype(dtype)}, got {value.dtype}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
        want = "[" + ",".join("N" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{owner}: field '{field}' must have shape {want}, got {list(value.shape)}")


@dataclass
class Scene:
    """One labelled point or voxel set.

    Attributes:
        coords: float32 [N,3] point positions or voxel centres, metres.
        colors: uint8 [N,3] RGB.
        semantic: int64 [N] ScanNet-20 index 0..19, -100 = ignore.
        instance: int64 [N] instance id, 0 = none / stuff.
        normals: float32 [N,3] unit normals, optional.
        tsdf: float32 [N] truncated signed distance / truncation distance in [-1,1], optional.
        weight: float32 [N] TSDF integration weight (number of observations), optional.
        grid: int32 [N,3] integer voxel coordinates (coords = grid * voxel_size), optional.
        voxel_size: grid spacing in metres when `grid` is given.
        name: scene name.
        image2d: float32 [N, IMAGE2D_CHANNELS] the 2D network's class probabilities over every
            pixel that hit the voxel (mean, max, log(1 + pixels)), optional.
    """

    coords: np.ndarray
    colors: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    normals: np.ndarray | None = None
    tsdf: np.ndarray | None = None
    weight: np.ndarray | None = None
    grid: np.ndarray | None = None
    voxel_size: float | None = None
    name: str = ""
    image2d: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, source: str | None = None) -> None:
        """Check dtypes, shapes and label ranges; raise ValueError naming `source` and the field."""
        owner = source or f"Scene {self.name!r}"
        _check_array(owner, "coords", self.coords, np.dtype(np.float32), (None, 3))
        n = self.coords.shape[0]
        _check_array(owner, "colors", self.colors, np.dtype(np.uint8), (n, 3))
        _check_array(owner, "semantic", self.semantic, np.dtype(np.int64), (n,))
        _check_array(owner, "instance", self.instance, np.dtype(np.int64), (n,))
        if self.normals is not None:
            _check_array(owner, "normals", self.normals, np.dtype(np.float32), (n, 3))
        for f in ("tsdf", "weight"):
            v = getattr(self, f)
            if v is not None:
                _check_array(owner, f, v, np.dtype(np.float32), (n,))
        if self.image2d is not None:
            _check_array(owner, "image2d", self.image2d, np.dtype(np.float32), (n, IMAGE2D_CHANNELS))
        if self.grid is not None:
            _check_array(owner, "grid", self.grid, np.dtype(np.int32), (n, 3))
            if self.voxel_size is None or not self.voxel_size > 0:
                raise ValueError(f"{owner}: field 'voxel_size' must be > 0 when 'grid' is given")
        if n and not np.isfinite(self.coords).all():
            raise ValueError(f"{owner}: field 'coords' contains non-finite values")
        bad = (self.semantic != IGNORE_INDEX) & ((self.semantic < 0) | (self.semantic >= NUM_CLASSES))
        if bad.any():
            v = int(self.semantic[bad][0])
            raise ValueError(f"{owner}: field 'semantic' has id {v} outside 0..{NUM_CLASSES - 1} / {IGNORE_INDEX}")
        if n and self.instance.min() < 0:
            raise ValueError(f"{owner}: field 'instance' has negative id {int(self.instance.min())}")

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def subset(self, index: np.ndarray) -> Scene:
        """Rows selected by a bool mask [N] or an integer index array."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v[index] if isinstance(v, np.ndarray) else v
        return Scene(**kw)

    def with_(self, **changes: Any) -> Scene:
        """Copy with some fields replaced (validated)."""
        return replace(self, **changes)

    def arrays(self) -> dict[str, np.ndarray]:
        """The non-None array fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), np.ndarray)}


@dataclass
class Frame:
    """One RGB-D frame; colour is registered to depth (same size).

    color uint8 [H,W,3]; depth float32 [H,W] metres (0 = invalid);
    semantic int64 [H,W] ScanNet-20 / -100 and instance int64 [H,W] (0 = none) when known.
    """

    color: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None


def check_frame(frame: Frame, width: int, height: int, where: str) -> Frame:
    """Validate a frame against the expected image size; raise ValueError naming `where`."""
    d, c = frame.depth, frame.color
    if not isinstance(d, np.ndarray) or d.ndim != 2:
        raise ValueError(f"{where}: field 'depth' must be a [H,W] array")
    if d.shape != (height, width):
        raise ValueError(
            f"{where}: field 'depth' size mismatch: got {d.shape[1]}x{d.shape[0]}, expected {width}x{height}"
        )
    if not isinstance(c, np.ndarray) or c.shape != (height, width, 3) or c.dtype != np.uint8:
        got = getattr(c, "shape", None)
        raise ValueError(f"{where}: field 'color' must be uint8 [{height},{width},3], got {got}")
    for f in ("semantic", "instance"):
        v = getattr(frame, f)
        if v is not None and v.shape != (height, width):
            raise ValueError(f"{where}: field '{f}' size mismatch: got {v.shape}, expected {(height, width)}")
    return frame


def check_pose(pose: Any, where: str) -> np.ndarray:
    """Return a float64 [4,4] rigid (rotation + translation, no reflection) camera-to-world pose
    or raise ValueError naming `where`."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"{where}: field 'pose' must be 4x4, got shape {list(p.shape)}")
    if not np.isfinite(p).all():
        raise ValueError(f"{where}: field 'pose' contains non-finite values")
    r = p[:3, :3]
    rigid = np.allclose(r @ r.T, np.eye(3), atol=1e-3) and np.linalg.det(r) > 0
    if not rigid or not np.allclose(p[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{where}: field 'pose' is not a rigid transform (orthonormal right-handed rotation, "
                         f"last row 0 0 0 1)")
    return p


def check_intrinsic(k: Any, where: str) -> np.ndarray:
    """Return a float64 [3,3] pinhole intrinsic (from a 3x3 or 4x4 matrix) or raise ValueError."""
    k = np.asarray(k, dtype=np.float64)
    if k.shape == (4, 4):
        k = k[:3, :3]
    if k.shape != (3, 3):
        raise ValueError(f"{where}: field 'intrinsic' must be 3x3 or 4x4, got {list(k.shape)}")
    if not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"{where}: field 'intrinsic' must be finite with fx, fy > 0")
    return k


class SkippedFrameWarning(UserWarning):
    """A frame was skipped (unreadable, non-finite or non-rigid pose, no valid depth)."""


def frame_label(scene: str, index: int, file_id: int) -> str:
    """How a frame is named in messages: ``<scene> frame <index>``, plus ``(file <id>)`` when
    the sequence is subsampled and the two differ."""
    return f"{scene} frame {index}" + (f" (file {file_id})" if file_id != index else "")


class FrameSequence(ABC):
    """A reader of posed RGB-D frames.

    Subclasses set `intrinsic` (float64 [3,3], of the depth image; colour is resampled to it),
    `width`, `height` (pixels) and `name`, and implement `__len__`, `pose`, `frame`.
    """

    intrinsic: np.ndarray
    width: int
    height: int
    name: str = ""

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def pose(self, i: int) -> np.ndarray:
        """Camera-to-world float64 [4,4] of frame i (OpenCV camera axes)."""

    @abstractmethod
    def frame(self, i: int) -> Frame:
        """Frame i (colour registered to depth)."""

    @property
    def has_labels(self) -> bool:
        """Whether frames carry per-pixel semantic / instance labels."""
        return False

    def poses(self) -> np.ndarray:
        """All poses, float64 [T,4,4]."""
        return np.stack([self.pose(i) for i in range(len(self))]) if len(self) else np.zeros((0, 4, 4))

    def __iter__(self) -> Iterator[tuple[np.ndarray, Frame]]:
        for i in range(len(self)):
            yield self.pose(i), self.frame(i)

    def frame_id(self, i: int) -> int:
        """The file id of frame ``i`` (its number in the source; ``i`` unless subsampled)."""
        return self._index(i)

    def read(self, i: int) -> tuple[np.ndarray, Frame] | None:
        """(pose, frame) of frame ``i``, or None after a :class:`SkippedFrameWarning` naming it when
        either cannot be read."""
        try:
            return self.pose(i), self.frame(i)
        except (ValueError, OSError) as e:
            warnings.warn(f"skipping {frame_label(self.name, i, self.frame_id(i))}: {e}", SkippedFrameWarning,
                          stacklevel=3)  # fmt: skip
            return None

    def _index(self, i: int) -> int:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.name or type(self).__name__}: frame {i} out of range 0..{n - 1}")
        return i % n


class InMemorySequence(FrameSequence):
    """Frames held in memory or produced on demand (e.g. by a renderer).

    Args:
        intrinsic: float64 [3,3] pinhole intrinsic for `width` x `height`.
        poses: float64 [T,4,4] camera-to-world.
        frames: a sequence of T frames, or a callable `i -> frame`; a frame is any object with
            `color`, `depth` and optional `semantic`, `instance` attributes (e.g. `RGBDFrame`).
        width, height: image size in pixels.
        has_labels: whether frames carry labels.
    """

    def __init__(
        self,
        intrinsic: np.ndarray,
        poses: np.ndarray,
        frames: Sequence[Any] | Callable[[int], Any],
        width: int,
        height: int,
        name: str = "",
        has_labels: bool = True,
    ) -> None:
        self.name = name
        self.intrinsic = check_intrinsic(intrinsic, f"sequence {name!r}")
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"sequence {name!r}: field 'poses' must be [T,4,4], got {list(poses.shape)}")
        self._poses = poses
        self._frames = frames
        if not callable(frames) and len(frames) != len(poses):
            raise ValueError(f"sequence {name!r}: {len(frames)} frames but {len(poses)} poses")
        self.width, self.height = int(width), int(height)
        self._has_labels = has_labels

    def __len__(self) -> int:
        return int(self._poses.shape[0])

    @property
    def has_labels(self) -> bool:
        return self._has_labels

    def pose(self, i: int) -> np.ndarray:
        i = self._index(i)
        return check_pose(self._poses[i], f"sequence {self.name!r} frame {i}")

    def frame(self, i: int) -> Frame:
        i = self._index(i)
        f = self._frames(i) if callable(self._frames) else self._frames[i]
        fr = Frame(
            color=f.color,
            depth=f.depth,
            semantic=getattr(f, "semantic", None),
            instance=getattr(f, "instance", None),
        )
        return check_frame(fr, self.width, self.height, f"sequence {self.name!r} frame {i}")

