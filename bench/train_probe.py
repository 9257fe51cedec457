"""Training probe: a plain semantic-only loop that isolates what limits learning.

Trains the main job's network (small model, cross-entropy only, AdamW + one-cycle) on training
groups of the synthetic set without Lightning and, every ``--eval-every`` steps, scores it on
complete reconstructions of training and validation rooms with the BatchNorm statistics set
three ways: ``running`` (the EMA the model carries, what eval and export use), ``recal``
(recomputed from ``--recal`` training batches, :func:`insconv.models.recalibrate_batchnorm`)
and ``batch`` (each room normalised by its own statistics, an upper bound that no deployed
model has). One row per evaluation and statistics: mIoU / overall accuracy on train and val rooms, and
the seconds of training so far (group loading included, evaluation not).

    .venv/bin/python bench/train_probe.py                                   # 600 steps, 1 group per step
    .venv/bin/python bench/train_probe.py --batch-size 2 --max-voxels 5000  # 2 rooms in every BatchNorm
    .venv/bin/python bench/train_probe.py --class-balance 0.5 --features color normal
    .venv/bin/python bench/train_probe.py --extra-root data/more_rooms      # more training rooms
    .venv/bin/python bench/train_probe.py --train-rooms 1 --no-augment --steps 100 --eval-every 50  # overfit
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from insconv.data.labels import IGNORE_INDEX, NUM_CLASSES
from insconv.data.train.collate import GroupBatch, collate_groups
from insconv.data.train.datamodule import read_split
from insconv.data.train.groups import CachedSource, GroupBuilder, feature_channels
from insconv.data.train.transforms import AugmentConfig
from insconv.losses import balanced_class_weights
from insconv.metrics.semantic import confusion_matrix, scores_from_confusion
from insconv.models import InsConvNet, recalibrate_batchnorm

EVAL_ROOMS = 6  # training rooms scored beside the validation rooms


def _sources(cache: Path, split_dir: Path, split: str) -> list[CachedSource]:
    return [CachedSource(cache, n) for n in read_split(split_dir / f"scannetv2_{split}.txt")]


@torch.no_grad()
def score(net: InsConvNet, batches: list[GroupBatch], bn: str) -> tuple[float, float]:
    """(mIoU, overall accuracy) of ``net`` on ``batches``; ``bn``: running | batch."""
    net.eval()
    norms = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    if bn == "batch":
        for m in norms:
            m.train()
            m.track_running_stats, m.saved = False, (m.running_mean, m.running_var)
            m.running_mean = m.running_var = None
    cm = sum(confusion_matrix(net(b.sparse()).logits, b.semantic, NUM_CLASSES, IGNORE_INDEX) for b in batches)
    if bn == "batch":
        for m in norms:
            m.track_running_stats = True
            m.running_mean, m.running_var = m.saved
    net.train()
    s = scores_from_confusion(cm)
    return float(s["miou"]), float(s["oacc"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("data/synthetic"), help="data set root (%(default)s)")
    p.add_argument("--cache", type=Path, default=None, help="scene cache (default: ROOT/cache)")
    p.add_argument("--split-dir", type=Path, default=None, help="scannetv2_{train,val}.txt (default: ROOT)")
    p.add_argument("--extra-root", type=Path, default=None, help="a second set whose train rooms are added")
    p.add_argument("--voxel-size", type=float, default=0.05, help="m (%(default)s)")
    p.add_argument("--train-rooms", type=int, default=None, help="use only the first N training rooms")
    p.add_argument("--features", nargs="+", default=["color"])
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--eval-every", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=1, help="groups (rooms) per step")
    p.add_argument("--max-voxels", type=int, default=10000, help="crop of each group (complete voxels)")
    p.add_argument("--lr", type=float, default=1e-2)
    p.add_argument("--class-balance", type=float, default=0.0, help="power of the class weights (0 = none)")
    p.add_argument("--no-augment", action="store_true")
    p.add_argument("--recal", type=int, default=32, help="training batches of the recalibrated statistics")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    cache, splits = a.cache or a.root / "cache", a.split_dir or a.root
    train = _sources(cache, splits, "train")
    if a.extra_root is not None:
        train += _sources(a.extra_root / "cache", a.extra_root, "train")
    train = train[: a.train_rooms]
    val = _sources(cache, splits, "val")
    feats = tuple(a.features)
    builder = GroupBuilder(voxel_size=a.voxel_size, features=feats, num_partial=0, max_voxels=a.max_voxels,
                           augment=None if a.no_augment else AugmentConfig())  # fmt: skip
    plain = GroupBuilder(voxel_size=a.voxel_size, features=feats, num_partial=0, augment=None)

    def rooms(srcs: list[CachedSource]) -> list[GroupBatch]:
        return [collate_groups([plain.build(s, rng, augment=False, crop=False)]) for s in srcs]

    def batch() -> GroupBatch:
        return collate_groups([builder.build(train[int(rng.integers(len(train)))], rng) for _ in range(a.batch_size)])

    eval_train, eval_val = rooms(train[:EVAL_ROOMS]), rooms(val)
    counts = np.zeros(NUM_CLASSES, np.int64)
    for s in train:
        y = s.complete().semantic
        counts += np.bincount(y[y >= 0], minlength=NUM_CLASSES)
    weight = torch.tensor(balanced_class_weights(counts.tolist(), a.class_balance), dtype=torch.float32)
    net = InsConvNet(feature_channels(feats), m=16, levels=5, reps=1, num_classes=NUM_CLASSES, embed_dim=8)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=a.lr, total_steps=a.steps, pct_start=0.05)
    print(f"{len(train)} train rooms, {len(val)} val rooms; {a.steps} steps of {a.batch_size} group(s) "
          f"cropped to {a.max_voxels} voxels; features {list(feats)}; class balance {a.class_balance}")  # fmt: skip
    print("\n| step | loss | BN stats | train mIoU | train oAcc | val mIoU | val oAcc | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    train_s, ema, voxels = 0.0, None, 0
    for step in range(1, a.steps + 1):
        t0 = time.perf_counter()
        b = batch()
        voxels += b.coords.shape[0]
        loss = F.cross_entropy(net(b.sparse()).logits, b.semantic, weight=weight, ignore_index=IGNORE_INDEX)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        train_s += time.perf_counter() - t0
        ema = loss.item() if ema is None else 0.95 * ema + 0.05 * loss.item()
        if step % a.eval_every and step != a.steps:
            continue
        rows = [("running", score(net, eval_train, "running"), score(net, eval_val, "running"))]
        state = {k: v.clone() for k, v in net.state_dict().items()}
        recalibrate_batchnorm(net, [batch().sparse() for _ in range(a.recal)])
        rows.append(("recal", score(net, eval_train, "running"), score(net, eval_val, "running")))
        net.load_state_dict(state)  # training goes on with its own statistics
        rows.append(("batch", score(net, eval_train, "batch"), score(net, eval_val, "batch")))
        for name, (tm, to), (vm, vo) in rows:
            print(f"| {step} | {ema:.3f} | {name} | {100 * tm:.1f} | {100 * to:.1f} | {100 * vm:.1f} | "
                  f"{100 * vo:.1f} | {train_s:.0f} |", flush=True)  # fmt: skip
    print(f"\ntraining (loading included, evaluation not): {voxels / a.steps:.0f} voxels per step, "
          f"{a.steps / train_s:.2f} steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
