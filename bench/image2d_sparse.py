"""SCN's sparse form against the dense 2D network on the pixels each frame brings new (those whose
voxel the frame's TSDF change set adds or changes; cached masks, ``insconv.image.pixel_masks``),
over the val scans: time per frame of the dense run on the whole frame, of the exact new-pixel
form as served (``logits_at``) and of the sparse form on the pixel set (and again with that set's
kernel maps and conv plans already built: what the engine's per-set bookkeeping costs), and the
pixel mIoU / oAcc of each on those pixels' labels (the dense network on the whole frame for
reference).

    .venv/bin/python bench/image2d_sparse.py --dense <2D ckpt> --sparse <sparse 2D ckpt>
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from insconv.data.datasets.scannet import ScanNetDataset
from insconv.data.labels import NUM_CLASSES
from insconv.image.new_pixels import logits_at
from insconv.image.pixel_masks import PixelMasks
from insconv.image.sparse_network import pixel_set
from insconv.lit.checkpoint import read_image_network
from insconv.metrics import SemanticMetrics
from insconv.sparse import KernelMapCache

ROWS = ("dense, whole frame", "dense, whole frame: new pixels", "exact new-pixel form", "sparse form",
        "sparse form, kernel maps given")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dense", type=Path, required=True, help="the dense 2D network's checkpoint")
    p.add_argument("--sparse", type=Path, required=True, help="its sparse form's (experiment=image2d_sparse)")
    p.add_argument("--root", type=Path, default=Path("data/synthetic"), help="(%(default)s)")
    p.add_argument("--split", default="val", help="scannetv2_<split>.txt under --root (%(default)s)")
    p.add_argument("--frame-step", type=int, default=10, help="evaluate every k-th frame (%(default)s)")
    p.add_argument("--voxel-size", type=float, default=0.05, help="(%(default)s)")
    p.add_argument("--threads", type=int, default=1, help="(%(default)s)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    dense, sparse = read_image_network(a.dense)[0], read_image_network(a.sparse)[0]
    scans = ScanNetDataset(a.root)
    names = (a.root / f"scannetv2_{a.split}.txt").read_text().split()
    seqs = [scans.frames(n) for n in names]
    masks = PixelMasks(a.root / "cache", voxel_size=a.voxel_size)
    masks.ensure(seqs)
    metrics = {r: SemanticMetrics(NUM_CLASSES) for r in ROWS}
    times: dict[str, list[float]] = {r: [] for r in ROWS if r != ROWS[1]}
    fractions = []
    for seq in seqs:
        for i in range(a.frame_step, len(seq), a.frame_step):  # frame 0: everything is new
            fr = seq.frame(i)
            mask = torch.from_numpy(masks.mask(seq.name, i))
            if not bool(mask.any()):
                continue
            image = torch.from_numpy(fr.color).permute(2, 0, 1).float() / 255.0
            labels = torch.from_numpy(fr.semantic)
            with torch.no_grad():
                t0 = time.perf_counter()
                whole = dense(image[None])[0]
                t1 = time.perf_counter()
                exact = logits_at(dense, image, mask).logits
                t2 = time.perf_counter()
                coords, colors = pixel_set(image[None], mask[None])
                cache = KernelMapCache()
                own = sparse(coords, colors, cache)
                t3 = time.perf_counter()
                sparse(coords, colors, cache)  # the maps and conv plans of this set built: the rest of the cost
                t4 = time.perf_counter()
            for row, dt in zip((ROWS[0], ROWS[2], ROWS[3], ROWS[4]), (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                times[row].append(dt)
            fractions.append(float(mask.float().mean()))
            metrics[ROWS[0]].update(whole.argmax(0).reshape(-1), labels.reshape(-1))
            for row, logits in ((ROWS[1], whole[:, mask].T), (ROWS[2], exact), (ROWS[3], own), (ROWS[4], own)):
                metrics[row].update(logits.argmax(1), labels[mask])
    dense_ms = 1e3 * np.median(times[ROWS[0]])
    print(f"{a.split} scans {', '.join(names)}: every {a.frame_step}th frame ({len(fractions)} frames), new pixels "
          f"{100 * np.mean(fractions):.1f} % of the frame (mean), {a.threads} thread(s)\n")  # fmt: skip
    print("| 2D network | pixels | ms per frame (median) | of the dense run | mIoU | oAcc |\n"
          "| --- | --- | --- | --- | --- | --- |")
    for row in ROWS:
        s = metrics[row].compute()
        ms = 1e3 * np.median(times[row]) if row in times else float("nan")
        where = "all" if row == ROWS[0] else "new"
        cost = f"{ms:.1f} | {ms / dense_ms:.2f}" if row in times else "- | -"
        print(f"| {row} | {where} | {cost} | {100 * float(s['miou']):.1f} | {100 * float(s['oacc']):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
