"""New-pixel-only 2D inference against the dense 2D run, per frame of a scan: the pixels a
frame brings something new (those whose voxel the frame's TSDF change set adds or changes;
``--new-only``: those it adds), the exact form's logits there (``insconv.image.new_pixels.logits_at``:
the per-layer boxes alone, and as served, the dense run above 40 % of its work) against the
whole frame's (``ImageSegNet``): times, the boxes' share of the dense run's multiply-adds, the
floor of any exact form (the multiply-adds of the positions the wanted pixels need, per
position), and the largest deviation from the dense logits at those pixels.

    .venv/bin/python bench/image2d_new_pixels.py                                 # a val room of data/synthetic
    .venv/bin/python bench/image2d_new_pixels.py --checkpoint <2D ckpt> --scan data/synthetic/scans/scene0024_00
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from insconv.data.datasets.scannet import scan_frames
from insconv.data.recon.tsdf import ReconstructionConfig
from insconv.image import ImageSegNet
from insconv.image.new_pixels import logits_at
from insconv.image.pixel_masks import new_pixel_masks
from insconv.lit.checkpoint import read_image_network


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scan", type=Path, default=Path("data/synthetic/scans/scene0024_00"), help="(%(default)s)")
    p.add_argument("--checkpoint", type=Path, default=None, help="2D network (default: random ImageSegNet)")
    p.add_argument("--frames", type=int, default=60, help="first frames of the scan (%(default)s)")
    p.add_argument("--voxel-size", type=float, default=0.05, help="(%(default)s)")
    p.add_argument("--threads", type=int, default=1, help="(%(default)s)")
    p.add_argument("--new-only", action="store_true", help="only the pixels of voxels the frame adds")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    net = read_image_network(a.checkpoint)[0] if a.checkpoint else ImageSegNet().eval()
    seq = scan_frames(a.scan, max_frames=a.frames)
    if seq is None:
        raise SystemExit(f"{a.scan}: no frames")
    masks = new_pixel_masks(seq, ReconstructionConfig(voxel_size=a.voxel_size), changed=not a.new_only)
    rows = []
    for i in range(len(seq)):
        fr, mask = seq.frame(i), torch.from_numpy(masks[i])
        image = torch.from_numpy(fr.color).permute(2, 0, 1).float() / 255.0
        t0 = time.perf_counter()
        with torch.no_grad():
            dense = net(image[None])[0]
        t1 = time.perf_counter()
        boxes = logits_at(net, image, mask, dense_above=1.0)
        t2 = time.perf_counter()
        served = logits_at(net, image, mask)
        t3 = time.perf_counter()
        err = max(float((run.logits - dense[:, mask].T).abs().max()) for run in (boxes, served)) if mask.any() else 0.0
        rows.append((float(mask.float().mean()), boxes.work_fraction, boxes.needed_fraction, t1 - t0, t2 - t1,
                     t3 - t2, err))  # fmt: skip
    r = np.array(rows[1:])  # frame 0: everything is new
    frac, work, floor, dense_s, boxes_s, served_s, err = r.T
    print(f"{a.scan.name}, frames 1-{len(rows) - 1}, {seq.width}x{seq.height}, ImageSegNet width {net.width} depth "
          f"{net.depth}, {'new' if a.new_only else 'new and changed'} voxels' pixels, {a.threads} thread(s)\n")
    print("| statistic | pixels | box work | floor work | dense ms | boxes ms | served ms | served / dense | "
          "max abs dev |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    for name, f in (("median", np.median), ("mean", np.mean), ("p90", lambda v: np.percentile(v, 90))):
        print(f"| {name} | {100 * f(frac):.1f} % | {100 * f(work):.1f} % | {100 * f(floor):.1f} % | "
              f"{1e3 * f(dense_s):.1f} | {1e3 * f(boxes_s):.1f} | {1e3 * f(served_s):.1f} | "
              f"{f(served_s / dense_s):.2f} | {f(err):.1e} |")  # fmt: skip
    print(f"\nsum over the frames / dense: boxes {boxes_s.sum() / dense_s.sum():.2f}, served "
          f"{served_s.sum() / dense_s.sum():.2f}; floor of any exact form {floor.mean():.2f} of the dense work")
    return 0


if __name__ == "__main__":
    sys.exit(main())
