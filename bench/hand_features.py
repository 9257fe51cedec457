"""Hand-feature baseline: a per-voxel gradient-boosting classifier, the floor a 3D network must clear.

Per voxel of a complete reconstruction (the cache's level 1.0, the network's training input):
height above the scene's lowest voxel, the normal and |n_z|, colour (RGB in [0, 1]), the
voxel's 20 cm xy column (count, height of its lowest / highest voxel, the voxel's height above
the column's lowest and below its highest voxel), the occupancy of the 3 x 3 x 3 and 7 x 7 x 7
voxel neighbourhoods, and the xy distance to the scene's bounding box. A class-balanced
``HistGradientBoostingClassifier`` is fitted on voxels sampled from the training rooms and
scored on every voxel of the training and validation rooms (mIoU / overall accuracy as
:mod:`insconv.metrics.semantic` computes them).

    .venv/bin/python bench/hand_features.py                       # data/synthetic, 24 / 6 rooms
    .venv/bin/python bench/hand_features.py --root data/synthetic --json out.json
    .venv/bin/python bench/hand_features.py --cache data/scannet/cache --split-dir data/scannet/raw
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import uniform_filter
from sklearn.ensemble import HistGradientBoostingClassifier

from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES, SCANNET20_CLASSES
from insconv.data.scene import Scene
from insconv.data.train.datamodule import read_split
from insconv.data.train.groups import CachedSource
from insconv.metrics.semantic import confusion_matrix, scores_from_confusion

COLUMN_CELL = 0.2  # m, xy column size
FEATURE_NAMES = ("height", "nx", "ny", "nz", "abs_nz", "r", "g", "b", "col_count", "col_min", "col_max",
                 "above_col_min", "below_col_max", "occ_3", "occ_7", "dist_bbox_xy")  # fmt: skip


def _neighbourhood_count(grid: np.ndarray, radius: int) -> np.ndarray:
    """Occupied voxels in the (2 radius + 1)^3 cube around each voxel of int [N, 3] ``grid``."""
    g = grid - grid.min(0) + radius
    dense = np.zeros(tuple(g.max(0) + radius + 1), np.float32)
    dense[g[:, 0], g[:, 1], g[:, 2]] = 1.0
    box = uniform_filter(dense, size=2 * radius + 1, mode="constant") * (2 * radius + 1) ** 3
    return box[g[:, 0], g[:, 1], g[:, 2]]


def hand_features(scene: Scene) -> np.ndarray:
    """float32 [N, len(FEATURE_NAMES)] features of a voxel scene (grid, normals and colours)."""
    if scene.grid is None or scene.normals is None:
        raise ValueError(f"scene {scene.name!r}: the hand features need a voxel grid and normals")
    pos = scene.coords.astype(np.float64)
    height = pos[:, 2] - pos[:, 2].min()
    cell = np.floor(pos[:, :2] / COLUMN_CELL).astype(np.int64)
    _, col, count = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    col = col.reshape(-1)
    ncol = count.size
    col_min = np.full(ncol, np.inf)
    col_max = np.full(ncol, -np.inf)
    np.minimum.at(col_min, col, height)
    np.maximum.at(col_max, col, height)
    lo, hi = pos[:, :2].min(0), pos[:, :2].max(0)
    dist_bbox = np.minimum(pos[:, :2] - lo, hi - pos[:, :2]).min(1)
    n = scene.normals.astype(np.float64)
    feats = [height, n[:, 0], n[:, 1], n[:, 2], np.abs(n[:, 2]), *(scene.colors.astype(np.float64).T / 255.0),
             count[col], col_min[col], col_max[col], height - col_min[col], col_max[col] - height,
             _neighbourhood_count(scene.grid, 1), _neighbourhood_count(scene.grid, 3), dist_bbox]  # fmt: skip
    return np.stack(feats, 1).astype(np.float32)


def room_set(cache: Path, split_file: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(features [N, F], labels [N]) of every complete reconstruction of a split."""
    names = read_split(split_file)
    if not names:
        raise ValueError(f"{split_file}: no scenes")
    out = []
    for name in names:
        scene = CachedSource(cache, name).complete()
        out.append((hand_features(scene), scene.semantic))
    return out


def score(model: HistGradientBoostingClassifier, rooms: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    cm = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
    for x, y in rooms:
        pred = torch.from_numpy(model.predict(x).astype(np.int64))
        cm += confusion_matrix(pred, torch.from_numpy(y), NUM_CLASSES, IGNORE_INDEX)
    s = scores_from_confusion(cm)
    return {"miou": float(s["miou"]), "oacc": float(s["oacc"]),
            "iou": {c: float(v) for c, v in zip(SCANNET20_CLASSES, s["iou"].tolist()) if v == v}}  # fmt: skip


def fit(rooms: list[tuple[np.ndarray, np.ndarray]], samples: int, iters: int,
        seed: int) -> HistGradientBoostingClassifier:
    x = np.concatenate([r[0] for r in rooms])
    y = np.concatenate([r[1] for r in rooms])
    keep = np.flatnonzero(y != IGNORE_INDEX)
    rng = np.random.default_rng(seed)
    if keep.size > samples:
        keep = rng.choice(keep, samples, replace=False)
    model = HistGradientBoostingClassifier(max_iter=iters, learning_rate=0.1, max_leaf_nodes=63,
                                           class_weight="balanced", early_stopping=False,
                                           random_state=seed)  # fmt: skip
    return model.fit(x[keep], y[keep])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("data/synthetic"), help="data set root (%(default)s)")
    p.add_argument("--cache", type=Path, default=None, help="scene cache (default: ROOT/cache)")
    p.add_argument("--split-dir", type=Path, default=None, help="scannetv2_{train,val}.txt (default: ROOT)")
    p.add_argument("--samples", type=int, default=100_000, help="training voxels sampled (%(default)s)")
    p.add_argument("--iters", type=int, default=100, help="boosting iterations (%(default)s)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="fit seeds (%(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    p.add_argument("--score-train", type=int, default=None, metavar="K",
                   help="score only the first K training rooms (all; scoring is most of the time on large sets)")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    cache, splits = a.cache or a.root / "cache", a.split_dir or a.root
    train, val = (room_set(cache, splits / f"scannetv2_{s}.txt") for s in ("train", "val"))
    scored = len(train[: a.score_train])
    print(f"hand features of {len(train)} train / {len(val)} val rooms: {time.perf_counter() - t0:.1f} s"
          + (f" (train figures on the first {scored})" if scored < len(train) else ""))
    runs = []
    for seed in a.seeds:
        t1 = time.perf_counter()
        model = fit(train, a.samples, a.iters, seed)
        runs.append({"seed": seed, "train": score(model, train[: a.score_train]), "val": score(model, val),
                     "seconds": time.perf_counter() - t1})  # fmt: skip
    print("\n| seed | train mIoU | train oAcc | val mIoU | val oAcc | fit + score s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in runs:
        print(f"| {r['seed']} | {100 * r['train']['miou']:.1f} | {100 * r['train']['oacc']:.1f} | "
              f"{100 * r['val']['miou']:.1f} | {100 * r['val']['oacc']:.1f} | {r['seconds']:.0f} |")  # fmt: skip
    vm = np.array([r["val"]["miou"] for r in runs]) * 100
    tm = np.array([r["train"]["miou"] for r in runs]) * 100
    print(f"\nhand-feature baseline: val mIoU {vm.mean():.1f} +- {vm.std():.1f}, train mIoU {tm.mean():.1f} +- "
          f"{tm.std():.1f} ({len(runs)} seeds)")  # fmt: skip
    print(f"val IoU per class (seed {runs[0]['seed']}): "
          + ", ".join(f"{c} {100 * v:.0f}" for c, v in runs[0]["val"]["iou"].items()))
    if a.json is not None:
        a.json.write_text(json.dumps({"features": FEATURE_NAMES, "runs": runs,
                                      "val_miou_mean": float(vm.mean()), "val_miou_std": float(vm.std())}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
