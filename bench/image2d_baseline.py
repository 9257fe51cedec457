"""The 2D network alone, the 2D-only baseline of the joint 2D-3D paper: its pixel mIoU on the
frames, and its voxel mIoU when its class probabilities are projected onto the reconstructions
(argmax of the mean over the pixels that hit a voxel: the ``image2d`` input the 3D network
gets, computed into the cache as training computes it) per completeness level.

    .venv/bin/python bench/image2d_baseline.py --checkpoint logs/train/runs/<2D run>/checkpoints/<best>.ckpt
    .venv/bin/python bench/image2d_baseline.py --checkpoint C --root data/scannet --cache data/scannet/cache

Voxels no pixel hit (depth noise puts a pixel's point into a neighbour of the voxel the TSDF
settles on) get their hit neighbours' aggregate with ``--fill-radius`` (as ``data.image2d.fill_radius``);
voxels left without features count as predicted wrong in "all" and are left out of "hit".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from insconv.data.cache import SceneCache
from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES
from insconv.data.train.datamodule import read_split
from insconv.data.train.frames import FrameDataset
from insconv.image.scene_features import ImageFeatures
from insconv.lit.checkpoint import read_image_network
from insconv.metrics.semantic import confusion_matrix, scores_from_confusion


def pixel_scores(feats: ImageFeatures, scans: ScanNetDataset, names: list[str], frame_step: int) -> dict:
    ds = FrameDataset([scans.frames(n) for n in names], frame_step=frame_step, train=False)
    cm = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
    for i in range(len(ds)):
        color, sem = ds.read(i)
        pred = feats.probabilities([color])[0].argmax(0)
        cm += confusion_matrix(pred.reshape(-1).cpu(), torch.from_numpy(sem).reshape(-1), NUM_CLASSES, IGNORE_INDEX)
    s = scores_from_confusion(cm)
    return {"frames": len(ds), "miou": float(s["miou"]), "oacc": float(s["oacc"])}


def voxel_scores(cache: SceneCache, names: list[str]) -> dict[str, dict]:
    """Per level: voxels, share hit by a pixel, share with features (hit or filled), mIoU / oAcc over
    all voxels (without features = wrong) and over the hit ones."""
    cms: dict[str, dict[str, torch.Tensor]] = {}
    hits: dict[str, list[int]] = {}
    for name in names:
        for lv in cache.levels(name):
            s = cache.partial(name, lv)
            key = f"{lv:.3f}"
            hit = s.image2d[:, -1] > 0
            covered = s.image2d[:, :NUM_CLASSES].sum(1) > 0.5  # hit, or filled from hit neighbours
            pred = torch.from_numpy(s.image2d[:, :NUM_CLASSES].argmax(1).astype(np.int64))
            y = torch.from_numpy(s.semantic)
            wrong = torch.where(y == 0, torch.tensor(1), torch.tensor(0))  # a label that is not y
            pred_all = torch.where(torch.from_numpy(covered), pred, wrong)
            c = cms.setdefault(key, {"all": torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64),
                                     "hit": torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)})  # fmt: skip
            c["all"] += confusion_matrix(pred_all, y, NUM_CLASSES, IGNORE_INDEX)
            h = torch.from_numpy(hit)
            c["hit"] += confusion_matrix(pred[h], y[h], NUM_CLASSES, IGNORE_INDEX)
            n = hits.setdefault(key, [0, 0, 0])
            n[0], n[1], n[2] = n[0] + len(s), n[1] + int(hit.sum()), n[2] + int(covered.sum())
    out = {}
    for key in sorted(cms, key=float, reverse=True):
        a, h = scores_from_confusion(cms[key]["all"]), scores_from_confusion(cms[key]["hit"])
        out[key] = {"voxels": hits[key][0], "hit": hits[key][1] / max(1, hits[key][0]),
                    "covered": hits[key][2] / max(1, hits[key][0]), "miou": float(a["miou"]),
                    "oacc": float(a["oacc"]), "miou_hit": float(h["miou"]), "oacc_hit": float(h["oacc"])}  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="the 2D network (experiment=image2d)")
    p.add_argument("--root", type=Path, default=Path("data/synthetic"), help="data set root with scans/ (%(default)s)")
    p.add_argument("--cache", type=Path, default=None, help="scene cache (default: ROOT/cache)")
    p.add_argument("--split-dir", type=Path, default=None, help="scannetv2_{train,val}.txt (default: ROOT)")
    p.add_argument("--splits", nargs="+", default=["train", "val"], help="(%(default)s)")
    p.add_argument("--frame-step", type=int, default=1, help="frames projected onto voxels: every k-th (%(default)s)")
    p.add_argument("--pixel-frame-step", type=int, default=10, help="frames scored per pixel: every k-th (%(default)s)")
    p.add_argument("--max-scenes", type=int, default=None, help="at most this many scenes per split")
    p.add_argument("--fill-radius", type=int, default=0, help="unhit voxels take their neighbours' (%(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    net, record = read_image_network(a.checkpoint)
    feats = ImageFeatures(net, record["sha1"][:12], frame_step=a.frame_step, fill_radius=a.fill_radius)
    cache_root, split_dir = a.cache or a.root / "cache", a.split_dir or a.root
    scans = ScanNetDataset(a.root)
    result: dict = {"checkpoint": str(a.checkpoint), "tag": feats.tag, "splits": {}}
    for split in a.splits:
        names = read_split(split_dir / f"scannetv2_{split}.txt")[: a.max_scenes]
        t1 = time.perf_counter()
        computed = feats.ensure(cache_root, names, scans.scan_dir)
        seconds = time.perf_counter() - t1
        result["splits"][split] = {"scenes": len(names), "features_seconds": seconds, "computed": computed,
                                   "pixels": pixel_scores(feats, scans, names, a.pixel_frame_step),
                                   "levels": voxel_scores(SceneCache(cache_root, feats.tag), names)}  # fmt: skip
    print(f"2D network {a.checkpoint} (tag {feats.tag}, {record['config']}): {time.perf_counter() - t0:.0f} s\n")
    print("| split | scenes | pixel mIoU / oAcc (frames) | level | voxels | hit | with features | voxel mIoU / oAcc, "
          "all | voxel mIoU / oAcc, hit |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for split, r in result["splits"].items():
        px = r["pixels"]
        for key, v in r["levels"].items():
            print(f"| {split} | {r['scenes']} | {100 * px['miou']:.1f} / {100 * px['oacc']:.1f} ({px['frames']}) | "
                  f"{key} | {v['voxels']} | {100 * v['hit']:.1f} % | {100 * v['covered']:.1f} % | "
                  f"{100 * v['miou']:.1f} / {100 * v['oacc']:.1f} | "
                  f"{100 * v['miou_hit']:.1f} / {100 * v['oacc_hit']:.1f} |")  # fmt: skip
    if a.json is not None:
        a.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
