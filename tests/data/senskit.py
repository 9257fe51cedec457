"""Test-only: ScanNet ``.sens`` streams (version 4) written from an exported scan folder."""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from insconv.data.datasets.scannet import read_matrix


def exported_ids(scan_dir: Path) -> list[int]:
    return sorted(int(p.stem) for p in (scan_dir / "pose").glob("*.txt"))


def write_sens(scan_dir: Path, out: Path, depth_shift: float = 1000.0, version: int = 4,
               bad_pose: int | None = None) -> Path:  # fmt: skip
    """``out``: the exported frames of ``scan_dir`` as one ``.sens`` (JPEG bytes as exported, depth
    zlib-compressed); ``bad_pose``: frame whose pose is written as -inf (ScanNet has such frames)."""
    k = scan_dir / "intrinsic"
    mats = [read_matrix(k / f"{n}.txt")
            for n in ("intrinsic_color", "extrinsic_color", "intrinsic_depth", "extrinsic_depth")]
    ids = exported_ids(scan_dir)
    depth0 = np.array(Image.open(scan_dir / "depth" / f"{ids[0]}.png"))
    color0 = Image.open(scan_dir / "color" / f"{ids[0]}.jpg")
    name = b"StructureSensor"
    with open(out, "wb") as f:
        f.write(struct.pack("<IQ", version, len(name)) + name)
        for m in mats:
            f.write(struct.pack("<16f", *m.astype(np.float32).reshape(-1)))
        f.write(struct.pack("<ii4IfQ", 2, 1, color0.width, color0.height, depth0.shape[1], depth0.shape[0],
                            depth_shift, len(ids)))  # fmt: skip
        for i in ids:
            pose = read_matrix(scan_dir / "pose" / f"{i}.txt", field="pose").astype(np.float32)
            if i == bad_pose:
                pose = np.full((4, 4), -np.inf, np.float32)
            color = (scan_dir / "color" / f"{i}.jpg").read_bytes()
            depth = zlib.compress(np.array(Image.open(scan_dir / "depth" / f"{i}.png")).astype("<u2").tobytes())
            f.write(struct.pack("<16f4Q", *pose.reshape(-1), 1000 * i, 1000 * i, len(color), len(depth)))
            f.write(color + depth)
    return out


def sens_only_copy(scan_dir: Path, dest: Path) -> Path:
    """A copy of ``scan_dir`` that keeps its mesh and annotation files and holds its frames only as
    ``<scene>.sens`` (no exported folders): the layout of a ScanNet download before export."""
    dest.mkdir(parents=True)
    for p in scan_dir.iterdir():
        if p.is_file():
            shutil.copy2(p, dest / p.name)
    write_sens(scan_dir, dest / f"{scan_dir.name}.sens")
    return dest
