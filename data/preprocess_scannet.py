"""Preprocess a ScanNet v2 root (real, or our synthetic one) into the scene cache.

    python data/preprocess_scannet.py --root /datasets/scannet --out data/scannet/cache --split train
    python data/preprocess_scannet.py --root /datasets/scannet --out data/scannet/cache \\
        --split val --voxel-size 0.02 --frame-step 5 --workers 2

Per scan: mesh vertices (coord, color, normal, segment20, instance) and, when the exported frames
(color/, depth/, pose/, intrinsic/ from SensReader) exist, TSDF reconstructions at the requested
completeness levels. Resumable; failing scans are reported (exit code 1) and skipped.
"""

from __future__ import annotations

import argparse
import sys

from insconv.data.cache import CacheParams
from insconv.data.datasets.scannet_prepare import preprocess_scannet


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="ScanNet root holding scans/ and the split files")
    p.add_argument("--out", required=True, help="cache root to write")
    p.add_argument("--split", default=None, help="train | val | test (default: every scan found)")
    p.add_argument("--scenes", nargs="*", default=None, help="explicit scene names")
    p.add_argument("--voxel-size", type=float, default=0.05, help="reconstruction voxel size, m (%(default)s)")
    p.add_argument("--levels", type=float, nargs="+", default=[0.1, 0.25, 0.5, 0.75, 1.0])
    p.add_argument("--frame-step", type=int, default=1, help="use every k-th exported frame (%(default)s)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--no-reconstruct", action="store_true", help="mesh points only")
    p.add_argument("--no-tsv", action="store_true", help="ignore scannetv2-labels.combined.tsv")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--force", action="store_true", help="rebuild up-to-date scenes too")
    a = p.parse_args(argv)
    params = CacheParams(voxel_size=a.voxel_size, levels=tuple(a.levels), frame_step=a.frame_step,
                         max_frames=a.max_frames, reconstruct=not a.no_reconstruct)
    rep = preprocess_scannet(a.root, a.out, params, split=a.split, names=a.scenes, workers=a.workers,
                             use_tsv=not a.no_tsv, force=a.force)
    print(rep.summary())
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
