"""data/inspect_scene.py as a user runs it: PLYs, the frame contact sheet, invalid poses marked."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
from data.roomkit import write_tiny_scan
from PIL import Image

from insconv.data.cache import CacheParams
from insconv.data.datasets.scannet_prepare import preprocess_scannet_scan

SCRIPT = Path(__file__).resolve().parents[2] / "data" / "inspect_scene.py"


def _sheet(root: Path, out: Path) -> np.ndarray:
    res = subprocess.run([sys.executable, str(SCRIPT), "--root", str(root), "--out", str(out), "--frames", "4"],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    for mode in ("rgb", "semantic", "instance"):
        assert (out / f"scene0000_00_{mode}.ply").is_file()
    return np.array(Image.open(out / "scene0000_00_frames.png").convert("RGB")).astype(int)


def _red(img: np.ndarray) -> int:
    return int(((img[..., 0] >= 200) & (img[..., 1] <= 40) & (img[..., 2] <= 40)).sum())


def test_contact_sheet_marks_a_frame_with_an_invalid_pose(tmp_path):
    _, _, scan = write_tiny_scan(tmp_path, n=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        preprocess_scannet_scan(scan, tmp_path / "cache", CacheParams(voxel_size=0.1, levels=(0.5,)))
    clean = _sheet(tmp_path, tmp_path / "clean")
    (scan / "pose" / "1.txt").write_text("-inf -inf -inf -inf\n" * 4)
    marked = _sheet(tmp_path, tmp_path / "marked")
    assert _red(marked) > _red(clean) + 100
