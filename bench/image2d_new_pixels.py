"""New-pixel-only 2D inference against the dense 2D run, per frame of a scan: the pixels a
frame brings something new (those whose voxel the frame's TSDF change set adds or changes),
the exact form's logits there (``insconv.image.new_pixels.logits_at``) against the whole frame's
(``ImageSegNet``), its time, its share of the dense run's multiply-adds and its largest
deviation from the dense logits at those pixels.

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
from insconv.data.recon.tsdf import ReconstructionConfig, TSDFReconstructor
from insconv.image import ImageSegNet, backproject_pixels
from insconv.image.new_pixels import logits_at
from insconv.lit.checkpoint import read_image_network
from insconv.sparse.coords import pack_grid


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scan", type=Path, default=Path("data/synthetic/scans/scene0024_00"), help="(%(default)s)")
    p.add_argument("--checkpoint", type=Path, default=None, help="2D network (default: random ImageSegNet)")
    p.add_argument("--frames", type=int, default=60, help="first frames of the scan (%(default)s)")
    p.add_argument("--voxel-size", type=float, default=0.05, help="(%(default)s)")
    p.add_argument("--threads", type=int, default=1, help="(%(default)s)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    net = read_image_network(a.checkpoint)[0] if a.checkpoint else ImageSegNet().eval()
    seq = scan_frames(a.scan, max_frames=a.frames)
    if seq is None:
        raise SystemExit(f"{a.scan}: no frames")
    rc = ReconstructionConfig(voxel_size=a.voxel_size)
    recon = TSDFReconstructor(rc)
    rows = []
    for i in range(len(seq)):
        fr, pose = seq.frame(i), seq.pose(i)
        cs = recon.integrate(fr.depth, fr.color, seq.intrinsic, pose)
        pix, grid = backproject_pixels(fr.depth, seq.intrinsic, pose, rc.voxel_size, rc.depth_min, rc.depth_max)
        new = np.isin(pack_grid(grid.numpy()), pack_grid(cs.grid))
        mask = torch.zeros(fr.depth.size, dtype=torch.bool)
        mask[pix[torch.from_numpy(new)]] = True
        mask = mask.reshape(fr.depth.shape)
        image = torch.from_numpy(fr.color).permute(2, 0, 1).float() / 255.0
        t0 = time.perf_counter()
        with torch.no_grad():
            dense = net(image[None])[0]
        t1 = time.perf_counter()
        run = logits_at(net, image, mask)
        t2 = time.perf_counter()
        err = float((run.logits - dense[:, mask].T).abs().max()) if mask.any() else 0.0
        rows.append((float(mask.float().mean()), run.work_fraction, t1 - t0, t2 - t1, err))
    r = np.array(rows[1:])  # frame 0: everything is new
    frac, work, dense_s, sparse_s, err = r.T
    print(f"{a.scan.name}, frames 1-{len(rows) - 1}, {seq.width}x{seq.height}, ImageSegNet width {net.width} depth "
          f"{net.depth}, {a.threads} thread(s)\n")  # fmt: skip
    print("| statistic | new pixels | work (of dense) | dense ms | new-pixel ms | new-pixel / dense | max abs dev |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, f in (("median", np.median), ("mean", np.mean), ("p90", lambda v: np.percentile(v, 90))):
        print(f"| {name} | {100 * f(frac):.1f} % | {100 * f(work):.1f} % | {1e3 * f(dense_s):.1f} | "
              f"{1e3 * f(sparse_s):.1f} | {f(sparse_s / dense_s):.2f} | {f(err):.1e} |")  # fmt: skip
    print(f"\nsum over the frames: new-pixel / dense = {sparse_s.sum() / dense_s.sum():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
