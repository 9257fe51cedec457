"""Recorded change sets: a run's TSDF output, kept to replay the stages after it elsewhere.

The TSDF integration needs open3d; selection, network, clustering and fusion do not. A
recording holds, per frame, the reconstruction's :class:`ChangeSet` and the camera (intrinsic,
pose, image size) in one compressed ``.npz``; :func:`replay` feeds it to an
:class:`~insconv.online.pipeline.OnlinePipeline` through ``process_changes``, on any device
(``bench/online_replay.py``: a GPU machine without open3d).

File layout (``FORMAT`` 1): per-voxel fields of all frames concatenated (``grid`` int32
``[M, 3]``, ``colors`` uint8 ``[M, 3]``, ``tsdf`` / ``weight`` float32 ``[M]``, ``semantic`` /
``instance`` int32 ``[M]``, ``is_new`` bool ``[M]``) with ``voxel_offsets`` int64 ``[F + 1]``;
``blocks`` int32 ``[B, 3]`` with ``block_offsets`` ``[F + 1]``; per frame ``frame`` int64
``[F]``, ``intrinsic`` ``[F, 3, 3]``, ``pose`` ``[F, 4, 4]``, ``image_hw`` int64 ``[F, 2]``;
``meta``: JSON (format, voxel size, free-form settings of the recording run).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from insconv.data.recon.tsdf import ChangeSet

FORMAT = 1
_VOXEL_FIELDS = {"grid": np.int32, "colors": np.uint8, "tsdf": np.float32, "weight": np.float32,
                 "semantic": np.int32, "instance": np.int32, "is_new": np.bool_}  # fmt: skip


@dataclass
class RecordedFrame:
    """One frame of a recording: its change set and camera (intrinsic ``[3, 3]``, pose
    ``[4, 4]`` camera-to-world, image ``(height, width)`` pixels)."""

    changes: ChangeSet
    intrinsic: np.ndarray
    pose: np.ndarray
    image_hw: tuple[int, int]


@dataclass
class Recording:
    """Frames of one sequence and the settings they were recorded with (JSON-able)."""

    frames: list[RecordedFrame]
    voxel_size: float
    meta: dict[str, Any]


def save_recording(path: str | Path, rec: Recording) -> Path:
    """Write ``rec`` to ``path`` (``.npz``, compressed); returns the path."""
    path = Path(path)
    frames = rec.frames
    cs = [f.changes for f in frames]
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in _VOXEL_FIELDS.items():
        parts = [np.asarray(getattr(c, name), dtype=dtype) for c in cs]
        empty = np.zeros((0, 3) if name in ("grid", "colors") else (0,), dtype)
        arrays[name] = np.concatenate(parts) if parts else empty
    arrays["voxel_offsets"] = np.cumsum([0] + [len(c.grid) for c in cs]).astype(np.int64)
    arrays["blocks"] = np.concatenate([c.blocks.astype(np.int32).reshape(-1, 3) for c in cs]) if cs else \
        np.zeros((0, 3), np.int32)  # fmt: skip
    arrays["block_offsets"] = np.cumsum([0] + [len(c.blocks) for c in cs]).astype(np.int64)
    arrays["frame"] = np.array([c.frame for c in cs], np.int64)
    arrays["intrinsic"] = np.array([f.intrinsic for f in frames], np.float64).reshape(-1, 3, 3)
    arrays["pose"] = np.array([f.pose for f in frames], np.float64).reshape(-1, 4, 4)
    arrays["image_hw"] = np.array([f.image_hw for f in frames], np.int64).reshape(-1, 2)
    meta = {"format": FORMAT, "voxel_size": float(rec.voxel_size), "settings": rec.meta}
    arrays["meta"] = np.array(json.dumps(meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def load_recording(path: str | Path) -> Recording:
    """Read a recording written by :func:`save_recording` (ValueError naming the file and
    field when it is not one)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a change-set recording ({e})") from e
    with z:
        missing = [k for k in (*_VOXEL_FIELDS, "voxel_offsets", "blocks", "block_offsets", "frame", "intrinsic",
                               "pose", "image_hw", "meta") if k not in z.files]  # fmt: skip
        if missing:
            raise ValueError(f"{path}: field '{missing[0]}' is missing (not a change-set recording)")
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: field 'meta.format' is {meta.get('format')!r}, expected {FORMAT}")
        a = {k: z[k] for k in z.files}
    vo, bo = a["voxel_offsets"], a["block_offsets"]
    n = len(a["frame"])
    if len(vo) != n + 1 or len(bo) != n + 1 or vo[-1] != len(a["grid"]) or bo[-1] != len(a["blocks"]):
        raise ValueError(f"{path}: field 'voxel_offsets' / 'block_offsets' does not match the frames")
    vs = float(meta["voxel_size"])
    frames = []
    for i in range(n):
        s = slice(int(vo[i]), int(vo[i + 1]))
        cs = ChangeSet(frame=int(a["frame"][i]), grid=a["grid"][s], colors=a["colors"][s], tsdf=a["tsdf"][s],
                       weight=a["weight"][s], semantic=a["semantic"][s].astype(np.int64),
                       instance=a["instance"][s].astype(np.int64), is_new=a["is_new"][s],
                       blocks=a["blocks"][int(bo[i]):int(bo[i + 1])], voxel_size=vs)  # fmt: skip
        hw = (int(a["image_hw"][i, 0]), int(a["image_hw"][i, 1]))
        frames.append(RecordedFrame(cs, a["intrinsic"][i], a["pose"][i], hw))
    return Recording(frames, vs, meta.get("settings", {}))


def record_frames(reconstructor, frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
                  ) -> list[RecordedFrame]:  # fmt: skip
    """Integrate ``(depth [H, W] m, color [H, W, 3] uint8, intrinsic, pose)`` frames with
    ``reconstructor`` (a :class:`~insconv.data.recon.tsdf.TSDFReconstructor`) and keep each
    frame's change set and camera."""
    out = []
    for depth, color, intrinsic, pose in frames:
        cs = reconstructor.integrate(depth, color, intrinsic, pose)
        out.append(RecordedFrame(cs, np.asarray(intrinsic, np.float64), np.asarray(pose, np.float64),
                                 (int(depth.shape[0]), int(depth.shape[1]))))  # fmt: skip
    return out


def replay(pipeline, frames: Iterable[RecordedFrame]) -> list:
    """Feed recorded frames to ``pipeline`` (``OnlinePipeline.process_changes``); returns the
    frame records (timings of every stage after the TSDF; ``tsdf`` = applying the change set)."""
    return [pipeline.process_changes(f.changes, f.intrinsic, f.pose, f.image_hw, f.changes.frame) for f in frames]
