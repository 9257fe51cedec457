"""Preprocess a SceneNN root (<id>/<id>.ply + <id>.xml [+ depth/, image/, trajectory.log])
into the scene cache.

    python data/preprocess_scenenn.py --root /datasets/scenenn --out data/scenenn/cache --frame-step 5

Resumable; failing scenes are reported (exit code 1) and skipped.
"""

from __future__ import annotations

import argparse
import sys

from insconv.data.cache import CacheParams
from insconv.data.datasets.scenenn import preprocess_scenenn


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="SceneNN root with one folder per scene id")
    p.add_argument("--out", required=True, help="cache root to write")
    p.add_argument("--scenes", nargs="*", default=None, help="explicit scene ids (default: all)")
    p.add_argument("--voxel-size", type=float, default=0.05, help="reconstruction voxel size, m (%(default)s)")
    p.add_argument("--levels", type=float, nargs="+", default=[0.1, 0.25, 0.5, 0.75, 1.0])
    p.add_argument("--frame-step", type=int, default=1)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--no-reconstruct", action="store_true", help="mesh points only")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--force", action="store_true")
    a = p.parse_args(argv)
    params = CacheParams(voxel_size=a.voxel_size, levels=tuple(a.levels), frame_step=a.frame_step,
                         max_frames=a.max_frames, reconstruct=not a.no_reconstruct)
    rep = preprocess_scenenn(a.root, a.out, params, names=a.scenes, workers=a.workers, force=a.force)
    print(rep.summary())
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
